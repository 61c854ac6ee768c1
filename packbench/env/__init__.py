"""The packing environment: PyBullet physics, heightmaps, candidates, gymnasium wrapper.

The gymnasium id ``packbench/Packing-v0`` is registered by ``import packbench`` (see
:mod:`packbench`), lazily: the entry point is a string, nothing heavy is imported.
"""
