"""Poisson Texture Harmonization: the texture regions (regions), the Γ-blended targets (targets),
the optimisation (harmonize), baking the new region's atlas (bake), the GLB (export), the stage
as a whole (fuse), its metrics (metrics, seam). Imports everything before it."""
