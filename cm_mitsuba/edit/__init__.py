"""From the user's request to the edited region: procedural shapes and edits (shapes), the
generator backends (backends), aligning M_e to M_o (align) and cutting out M_r (extract). Imports
mesh, io, render."""
