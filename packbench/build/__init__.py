"""The dataset build pipeline, from mesh sources to prepared objects.

Mesh sources and procedural shapes, watertight reconstruction, convex decomposition, the
per-object preparation and the built-in recipes.

Imports run one way: ``build`` uses ``poses`` (stable poses, their simulator check, dedup),
which uses ``env`` (the simulator), which uses ``datasets`` (the on-disk data model).
"""
