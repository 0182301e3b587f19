"""Poisson Geometry Blending: the mesh Boolean (boolean), the band's regions (region), the Poisson
solver (poisson), the blend and its guard (blend), the seam metrics (metrics) and the stage's files
(outputs). Imports mesh, fields, io, render."""
