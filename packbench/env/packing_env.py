"""Gymnasium environment ``packbench/Packing-v0`` over :class:`~packbench.env.core.PackingCore`.

Observation (a ``Dict``), with P points, N candidates and, for K > 1, a leading buffer axis:

* ``heightmap`` (nx, ny) float32, metres;
* ``points`` (P, 3) or (K, P, 3) float32, canonical clouds (docs/method/observation.md);
* ``candidates`` (N, 4) or (K, N, 4) float32 rows (θ, lx, ly, lz), zero padded;
* ``mask`` (N,) or (K, N) int8, 1 for real candidates.

Action: a candidate index (K = 1, ``Discrete(N)``) or ``(buffer slot, candidate index)``
(``MultiDiscrete([K, N])``). Reward: ``reward_scale * volume / V(C)`` per successful placement, 0
and termination on failure (docs/method/problem.md). ``info`` carries the placement, the utility so far, the
termination reason and, in ``info["timings"]``, the seconds of candidate generation and physics.

Example::

    import gymnasium as gym
    env = gym.make("packbench:packbench/Packing-v0", dataset="blockout")  # imports packbench
    obs, info = env.reset(seed=0)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from packbench.config import EnvConfig, with_overrides
from packbench.datasets.sequences import SequenceGenerator
from packbench.datasets.store import PreparedDataset, load_dataset
from packbench.env.core import PackingCore
from packbench.env.factory import env_config_for, make_generator
from packbench.types import ItemSequence, Observation

__all__ = ["PackingEnv"]


class PackingEnv(gym.Env):
    """Online 3D packing of a prepared dataset in a PyBullet bin.

    Args:
        dataset: a :class:`PreparedDataset`, a dataset folder, or a prepared dataset's name.
        config: environment config (default: the dataset's container and Δθ hint); ``overrides``
            apply on top of it.
        generator: sequence generator used when ``reset`` gets no ``options["sequence"]``.
        render_mode: None or ``"rgb_array"``.
        **overrides: EnvConfig fields to override (e.g. ``buffer_size=3``, ``sim={"mode": "partial"}``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        dataset: PreparedDataset | str = "blockout",
        config: EnvConfig | None = None,
        generator: SequenceGenerator | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ):
        self.dataset = dataset if isinstance(dataset, PreparedDataset) else load_dataset(dataset)
        if config is None:
            config = env_config_for(self.dataset, overrides)
        elif overrides:  # on top of a given config, as on top of the dataset's defaults
            config = with_overrides(config, overrides)
        self.config = config
        self.core = PackingCore(self.dataset, self.config)
        self.generator = generator or make_generator(self.dataset, shapes=self.config.shapes)[0]
        self.render_mode = render_mode
        cfg = self.config
        nx, ny = cfg.container.grid_shape(cfg.dh)
        k = cfg.buffer_size
        lead = () if k == 1 else (k,)
        self.observation_space = spaces.Dict({
            "heightmap": spaces.Box(0.0, np.inf, (nx, ny), np.float32),
            "points": spaces.Box(-np.inf, np.inf, lead + (cfg.n_points, 3), np.float32),
            "candidates": spaces.Box(
                np.zeros(lead + (cfg.n_candidates, 4), np.float32),
                np.broadcast_to(np.array([2 * np.pi, *cfg.container.size], np.float32),
                                lead + (cfg.n_candidates, 4)).copy(),
                dtype=np.float32,
            ),
            "mask": spaces.MultiBinary(lead + (cfg.n_candidates,)),
        })
        self.action_space = spaces.Discrete(cfg.n_candidates) if k == 1 else spaces.MultiDiscrete([k, cfg.n_candidates])
        self._obs: Observation | None = None

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode (Gymnasium API): an empty bin and the first object(s) of a sequence.

        Args:
            seed: seeds ``np_random``, which draws the sequence (when none is given) and the
                seed of the episode's point resampling and noise.
            options: ``{"sequence": ItemSequence}`` to play a given sequence instead of drawing one.

        Returns:
            ``(obs, info)``. ``obs`` is the ``Dict`` of the module docstring: the empty bin's
            heightmap (zeros), the canonical cloud(s) of the buffered object(s) and their
            candidates and mask. ``info`` holds ``utility`` (0.0), ``n_packed`` (0), ``sim_mode``
            and ``timings`` (``candidate_seconds``); no ``placement`` or ``reason`` yet.

        Raises:
            TypeError: ``options["sequence"]`` is not an :class:`ItemSequence`.
        """
        super().reset(seed=seed)
        seq = (options or {}).get("sequence")
        if seq is None:
            seq = self.generator(self.np_random)
        if not isinstance(seq, ItemSequence):
            raise TypeError("options['sequence'] must be an ItemSequence")
        self.core.reset(seq, seed=int(self.np_random.integers(2**63 - 1)))
        self._obs = self.core.observe("candidates")
        return self._pack(self._obs), self._info(None)

    def step(self, action):
        """Place one object at one candidate, simulate it to rest, observe the next decision (Gymnasium API).

        Args:
            action: the candidate row (K = 1), or ``(slot, row)`` with a buffer of K > 1. A row
                whose mask is 0 ends the episode (reason ``no_candidate``), it is not clipped.

        Returns:
            ``(obs, reward, terminated, truncated, info)``:

            * ``obs``: the next decision's ``Dict``; after termination the last one with an
              all-zero mask.
            * ``reward``: ``reward_scale * v / V(C)`` for a successful placement of an object of
              volume ``v`` (m^3) in a bin of volume ``V(C)``, so an episode's return is
              ``reward_scale`` times its utility; 0 for a failed one. Under ``fallout="discard"``
              the volume of objects knocked out of the bin is subtracted (the reward can be
              negative).
            * ``terminated``: the episode is over; ``info["reason"]`` says why: ``sequence_end``
              (every object placed), ``no_candidate`` (the action was not a valid row, or no
              buffered object has a valid candidate left), ``out_of_bounds`` (an object rests
              outside the bin; ``fallout="end"``) or ``unstable`` (the simulation blew up: a
              speed or energy limit, or NaN).
            * ``truncated``: always False; episodes end by the packing rules only.
            * ``info``: ``utility`` (packed volume / V(C)), ``n_packed``, ``sim_mode``, ``timings``
              (``candidate_seconds``, ``physics_seconds``), ``placement`` (the committed
              :class:`~packbench.types.Placement`, None for an invalid row) and ``reason``
              (``""`` while the episode runs).

        Raises:
            RuntimeError: called before :meth:`reset` or after the episode ended.
        """
        if self._obs is None:
            raise RuntimeError("PackingEnv.step before reset")
        if self.config.buffer_size == 1:
            slot, row = 0, int(np.asarray(action).reshape(-1)[0])
        else:
            slot, row = (int(v) for v in np.asarray(action).reshape(-1)[:2])
        if self.core.state.done:
            raise RuntimeError("PackingEnv.step after the episode ended; call reset")
        outcome = self.core.commit(slot, row, self._obs)
        if not outcome.terminated:
            self._obs = self.core.observe("candidates")
            outcome.terminated, outcome.reason = self.core.state.done, self.core.state.reason
        obs = self._pack(self._obs)
        return obs, float(outcome.reward), bool(outcome.terminated), False, self._info(outcome)

    def render(self):
        """A (240, 320, 3) uint8 image of the bin in ``rgb_array`` mode; None without a render mode."""
        if self.render_mode == "rgb_array":
            return self.core.sim.render()
        return None

    def close(self):
        """Disconnect the simulator; the env cannot be used afterwards."""
        self.core.close()

    # ------------------------------------------------------------------ helpers
    @property
    def observation(self) -> Observation:
        """The last :class:`Observation` (with object maps etc. for heuristics)."""
        return self._obs

    def _pack(self, obs: Observation) -> dict:
        cfg = self.config
        k = cfg.buffer_size
        pts = np.zeros((k, cfg.n_points, 3), np.float32)
        cand = np.zeros((k, cfg.n_candidates, 4), np.float32)
        mask = np.zeros((k, cfg.n_candidates), np.int8)
        for s, c in enumerate(obs.candidates_per_item):
            cand[s], mask[s] = c.actions, c.mask
            pts[s] = obs.points_per_item[s]
        if self.core.state.done:
            mask[:] = 0
        out = {"heightmap": obs.heightmap.astype(np.float32), "points": pts, "candidates": cand, "mask": mask}
        if k == 1:
            out.update(points=pts[0], candidates=cand[0], mask=mask[0])
        return out

    def _info(self, outcome) -> dict:
        st = self.core.state
        timings = Timings(candidate_seconds=self._obs.candidate_seconds if self._obs else 0.0)
        info = {"utility": self.core.utility, "n_packed": len(st.placements), "sim_mode": self.config.sim.mode,
                "timings": timings}
        if outcome is not None:
            timings["physics_seconds"] = outcome.sim_seconds
            info.update(placement=outcome.placement, reason=outcome.reason)
        return info


class Timings:
    """Wall-clock measurements in ``info["timings"]`` (seconds), read like a dict.

    Measurements are not part of the environment's state: two Timings compare equal whatever
    their values, so gymnasium's determinism checks compare states, not clocks.
    """

    def __init__(self, **values: float):
        self._values = dict(values)

    def __getitem__(self, key: str) -> float:
        return self._values[key]

    def __setitem__(self, key: str, value: float) -> None:
        self._values[key] = value

    def get(self, key: str, default: float | None = None) -> float | None:
        """The measurement ``key`` in seconds, or ``default`` when it was not taken."""
        return self._values.get(key, default)

    def as_dict(self) -> dict:
        """A plain ``{name: seconds}`` copy (for logs and JSON)."""
        return dict(self._values)

    def __repr__(self) -> str:
        return f"Timings({self._values})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Timings)

    __hash__ = None  # type: ignore[assignment]
