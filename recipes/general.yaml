# General (SPEC §8): daily-life objects. Default source: pybullet_data's random_urdfs (offline),
# scaled by one factor so the bin holds ~30 of them (see catalog.bin_scale).
prepare:
  stable:
    # Poses an object lands in less than 5% of the time are dropped (their mass is renormalised
    # onto the others); the paper's General set keeps ~2.3 poses per shape.
    min_probability: 0.05
