# General (docs/method/datasets.md): daily-life objects. Default source: pybullet_data's random_urdfs (offline),
# scaled by one factor so the bin holds ~30 of them (see catalog.bin_scale).
prepare:
  stable:
    # Poses an object lands in less than 5% of the time are dropped (their mass is renormalised
    # onto the others); the paper's General set keeps ~2.3 poses per shape.
    min_probability: 0.05
env:
  # docs/method/protocol.md: a finer FLB grid (Δg = 1 instead of the paper's 2) is the one finer setting that
  # helps. Measured on 200 General validation sequences (seed 2, full physics): the shipped policy
  # scores 23.96% at Δg = 1 vs 23.20% at Δg = 2 (+0.76 ± 0.42, 95% paired), at about 3x the
  # decision time. MTPE, BLBF and the other full-resolution heuristics search every cell anyway.
  dg: 1
