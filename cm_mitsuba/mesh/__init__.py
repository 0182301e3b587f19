"""Triangle meshes as arrays: the one sampler, edges, normals and volume (core), the validity
checks (checks), the band's remesher (remesh) and the textured-mesh container (objects). Imports no
other subpackage."""
