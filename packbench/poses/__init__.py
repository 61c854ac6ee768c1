"""Resting poses of an object: planar-stable poses, their simulator check, rotation-symmetric dedup."""
