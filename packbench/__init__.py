"""packbench: simulation-ready packing datasets from raw meshes, and benchmarks of online,
physically realizable 3D packing policies (after Zhao et al., "Learning Physically Realizable
Skills for Online Packing of General 3D Shapes", ACM TOG 2023).

Importing packbench is cheap: torch, pybullet, coacd and trimesh are imported only where used.
"""

__version__ = "0.1.0"

from packbench import registry  # noqa: E402  (light: no heavy imports)

__all__ = ["__version__", "registry"]
