# Known optimum: 16 non-convex pieces per solid (Voronoi cells exchanging vertical tabs; CoACD
# decomposes them), 100 instances.
prepare:
  cut:
    mode: jigsaw
    n_pieces: 16
    n_instances: 100
  decompose:
    preset: fast
