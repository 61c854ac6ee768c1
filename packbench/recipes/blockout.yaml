# BlockOut (docs/method/datasets.md): the 8 flat polycubes, no rescaling, axis-aligned rotations (Δθ = π/2).
# Cells are 0.059 m (PrepareConfig.blockout.cell_m; --set blockout.cell_m=0.06 for the method's
# text): the reference code's cells, with which the fifth layer fits under the 0.30 m top.
env:
  dtheta: pi/2
prepare:
  target_extent_m: 0.0
  stable:
    # Only the game's poses: a polycube resting on a diagonal hull face is stable but is not one
    # of them; the Z tetromino standing on its end (centre of mass over its support edge) is.
    axis_aligned: true
    keep_knife_edges: true
