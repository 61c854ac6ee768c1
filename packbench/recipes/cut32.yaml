# Known optimum: 32 convex Voronoi pieces per solid (0.85 of the bin's height), 100 instances.
prepare:
  cut:
    mode: voronoi
    n_pieces: 32
    n_instances: 100
