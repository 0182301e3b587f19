"""Poisson Texture Harmonization: the texture regions (regions), the Γ-blended targets (targets),
the optimisation (harmonize), baking and the GLB (bake), the stage as a whole (fuse), its metrics
(metrics, seam). Imports everything before it."""
