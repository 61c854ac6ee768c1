# Known optimum: 16 convex Voronoi pieces per solid (0.85 of the bin's height), 100 instances.
prepare:
  cut:
    mode: voronoi
    n_pieces: 16
    n_instances: 100
