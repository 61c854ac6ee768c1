"""packbench: simulation-ready packing datasets, and benchmarks of online 3D packing policies.

From raw meshes to prepared datasets, and benchmarks of online, physically realizable packing
policies (after Zhao et al., "Learning Physically Realizable Skills for Online Packing of General
3D Shapes", ACM TOG 2023).

Importing packbench is cheap: torch, pybullet, coacd and trimesh are imported only where used.
It also registers the gymnasium environment ``packbench/Packing-v0``, so Gymnasium's own
``gym.make("packbench:packbench/Packing-v0", dataset=...)`` works.
"""

import sys

__version__ = "0.1.0"

from packbench import registry  # noqa: E402  (light: no heavy imports)

__all__ = ["__version__", "registry", "GYM_ENV_ID"]

#: The gymnasium id of :class:`packbench.env.packing_env.PackingEnv`.
GYM_ENV_ID = "packbench/Packing-v0"


def _register_gym_env() -> None:
    """Register :data:`GYM_ENV_ID` with gymnasium; lazy, the entry point is a string."""
    import gymnasium

    if GYM_ENV_ID not in gymnasium.registry:
        gymnasium.register(id=GYM_ENV_ID, entry_point="packbench.env.packing_env:PackingEnv")


class _RegisterAfterGymnasiumImport:
    """A one-shot import hook: registers the env right after gymnasium itself is imported.

    Importing gymnasium here would cost ``import packbench`` (and so the CLI) a few hundred ms
    (it pulls numpy); when packbench is imported first, ``gym.make("packbench:...")`` imports
    nothing new, so the registration must ride on gymnasium's own import.
    """

    def find_spec(self, fullname, path=None, target=None):
        if fullname != "gymnasium":
            return None
        import importlib.util

        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(fullname)
        if spec is not None and spec.loader is not None and hasattr(spec.loader, "exec_module"):
            run = spec.loader.exec_module

            def exec_module(module):
                run(module)
                _register_gym_env()

            spec.loader.exec_module = exec_module  # this spec's own loader instance
        return spec


if "gymnasium" in sys.modules:  # e.g. gym.make("packbench:...") importing us
    _register_gym_env()
else:
    sys.meta_path.insert(0, _RegisterAfterGymnasiumImport())
