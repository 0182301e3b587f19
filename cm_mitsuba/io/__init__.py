"""Files: meshes and images read and written atomically (files), GLB written and read back by
glTF's rules (glb), sRGB transfer functions (color). Imports mesh."""
