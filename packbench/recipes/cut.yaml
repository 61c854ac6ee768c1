# Known optimum (packbench/build/cut.py): a solid of the bin's footprint and 0.85 of its height, cut
# into 8 convex Voronoi pieces; 3 instances, small enough to prepare in CI. Every level is --set
# cut.FIELD=VALUE away (n_pieces, n_instances, mode planar/voronoi/jigsaw, spread, tabs, fill).
prepare:
  cut:
    mode: voronoi
    n_pieces: 8
    n_instances: 3
