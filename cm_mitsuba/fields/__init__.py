"""Dr.Jit-traced fields on a grid: the signed-distance grid the geometry stage optimises (sdfgrid)
and the colour fields the texture stage optimises (colorfield). Imports mesh only."""
