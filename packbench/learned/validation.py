"""Validation during training: mean utility on held-out sequences (docs/method/training.md).

:class:`Validator` plays the first ``eval_episodes`` sequences of the dataset's ``validation``
split, each with its fixed episode seed, under ``eval_sim_mode`` physics — the same sequences for
every evaluation of a run, so successive validations compare policies, not draws.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Validator"]


class Validator:
    """The validation sequences of a run and the environment they are played in (built at first use).

    Args:
        dataset: the prepared dataset.
        env_overrides: the training environment's EnvConfig overrides; ``sim.mode`` is replaced
            by ``cfg.eval_sim_mode``.
        cfg: the run's :class:`~packbench.learned.config.TrainConfig` (``eval_episodes``,
            ``eval_sim_mode``, ``seed``, ``teacher``).
    """

    def __init__(self, dataset, env_overrides: dict, cfg):
        self.ds, self.cfg = dataset, cfg
        self.env_overrides = {**env_overrides, "sim": {**env_overrides.get("sim", {}), "mode": cfg.eval_sim_mode}}
        self._core = None
        self._sequences = None

    def _setup(self) -> None:
        from packbench.datasets.sequences import generate_sequences
        from packbench.env.core import PackingCore
        from packbench.env.factory import env_config_for, make_generator

        env_cfg = env_config_for(self.ds, self.env_overrides)
        self._core = PackingCore(self.ds, env_cfg)
        # validation selects the policy, so it draws from the training shapes only (env.shapes)
        self._sequences = generate_sequences(make_generator(self.ds, shapes=env_cfg.shapes)[0],
                                             self.cfg.eval_episodes, self.cfg.seed,
                                             "validation")

    def utility(self, method) -> float:
        """Mean utility of ``method`` (a registered-method object) over the validation sequences."""
        from packbench.env.episode import episode_seed, run_episode

        if self._core is None:
            self._setup()
        seed = self.cfg.seed
        return float(np.mean([run_episode(self._core, method, "eval", s, episode_seed(seed, s.sequence_id)).utility
                              for s in self._sequences]))

    def teacher(self) -> float:
        """Mean utility of the run's teacher heuristic."""
        from packbench.learned.demos import make_teacher

        if self._core is None:
            self._setup()
        return self.utility(make_teacher(self.cfg.teacher, self._core.dataset, self.cfg.teacher_order))

    def network(self, net, order_net=None) -> float:
        """Mean utility of the greedy policy of a placement network; ``net`` is left in training mode.

        Args:
            net: the placement network π.
            order_net: the ordering network π_s that picks the object with a buffer (K > 1;
                required there), or None.
        """
        from packbench.learned.ordering import LearnedOrder
        from packbench.learned.policy import LearnedPolicy

        if self._core is None:
            self._setup()
        order = None if order_net is None else LearnedOrder(order_net)
        try:
            return self.utility(LearnedPolicy.from_network(net, self._core.cfg, order=order))
        finally:
            net.train()
            if order_net is not None:
                order_net.train()

    def close(self) -> None:
        """Release the validation environment."""
        if self._core is not None:
            self._core.close()
            self._core = None
