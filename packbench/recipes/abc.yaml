# ABC (docs/method/datasets.md): mechanical CAD parts. Default source: procedural manifold3d CSG parts.
prepare:
  stable:
    min_probability: 0.05
