# BlockOut (SPEC §8): exact 6 cm polycubes; no rescaling; axis-aligned rotations.
env:
  dtheta: pi/2
prepare:
  target_extent_m: 0.0
