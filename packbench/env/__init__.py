"""The packing environment: PyBullet physics, heightmaps, candidates, gymnasium wrapper.

Importing this package registers ``packbench/Packing-v0`` with gymnasium (lazily: the entry
point is a string, nothing heavy is imported).
"""

try:  # gymnasium is a dependency, but keep `import packbench.env` working without it
    import gymnasium as _gym

    if "packbench/Packing-v0" not in _gym.registry:
        _gym.register(id="packbench/Packing-v0", entry_point="packbench.env.packing_env:PackingEnv")
except ImportError:  # pragma: no cover
    pass
