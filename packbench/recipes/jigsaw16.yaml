# Known optimum: 16 non-convex pieces per solid (Voronoi cells exchanging vertical box tabs; each
# piece carries its exact convex parts), 100 instances.
prepare:
  cut:
    mode: jigsaw
    n_pieces: 16
    n_instances: 100
