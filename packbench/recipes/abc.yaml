# ABC (docs/method/datasets.md): mechanical CAD parts. Default source: procedural manifold3d CSG parts.
env:
  sim:
    # Flanges, webs and pipe walls are thinner than a 1 cm cell: one ray per cell centre misses
    # them and the next object is landed through them (docs/method/observation.md).
    heightmap: cover
prepare:
  stable:
    min_probability: 0.05
