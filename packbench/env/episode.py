"""Playing one episode: a method against a :class:`~packbench.env.core.PackingCore`.

The benchmark runner, the training validation, the tuner and the plugin checks all play
episodes with :func:`run_episode`, so every method is scored by exactly the same loop.
"""

from __future__ import annotations

import time

import numpy as np

from packbench.types import EpisodeResult, ItemSequence

__all__ = ["episode_seed", "run_episode"]


def episode_seed(seed: int, sequence_id: int) -> int:
    """Seed of one episode (point resampling, random methods); equal for every method."""
    return int(np.random.SeedSequence(int(seed), spawn_key=(99, int(sequence_id))).generate_state(1)[0])


def run_episode(core, method, method_id: str, sequence: ItemSequence, seed: int,
                timeout_s: float = float("inf")) -> EpisodeResult:
    """Play one episode of ``method`` on ``sequence`` in ``core`` (a :class:`PackingCore`)."""
    core.reset(sequence, seed=seed)
    method.reset(seed)
    times: list[float] = []
    counts: list[tuple[int, int]] = []
    picks: list[tuple[int, int, int]] = []
    t_start = time.perf_counter()
    reason = core.state.reason
    while not core.state.done:
        if time.perf_counter() - t_start > timeout_s:
            reason = "timeout"
            break
        t0 = time.perf_counter()
        obs = core.observe(method.action_set, with_points=getattr(method, "needs_points", False))
        if core.state.done:  # no buffered object has a valid candidate: the bin is full
            times.append(time.perf_counter() - t0)
            break
        slot, row = method.select(obs)
        times.append(time.perf_counter() - t0)
        counts.append(_candidate_count(obs))
        picks.append(volume_rank(obs, int(slot)))
        core.commit(int(slot), int(row), obs)
    reason = core.state.reason or reason
    return EpisodeResult(
        method=method_id, sequence_id=sequence.sequence_id, utility=core.utility,
        n_packed=len(core.state.placements), product_utility=core.product_utility,
        decision_times=tuple(times), termination=reason, placements=tuple(core.state.placements),
        sim_mode=core.cfg.sim.mode, seed=seed, fallout=core.cfg.fallout, n_discarded=core.state.n_discarded,
        candidate_counts=tuple(counts), picks=tuple(picks),
    )


def volume_rank(obs, slot: int) -> tuple[int, int, int]:
    """``(larger, equal, buffered)``: where the object in ``slot`` stands by volume among the buffered objects.

    Of the ``buffered`` objects a method could pack (those with a valid candidate), ``larger``
    have more volume than the one in ``slot`` and ``equal`` (itself included) as much, within
    1e-12 m^3.
    """
    live = [k for k, c in enumerate(_candidate_sets(obs)) if c.n_valid > 0] or [slot]
    volumes = np.array([obs.items[k].volume for k in live], np.float64)
    mine = float(obs.items[slot].volume)
    larger = int((volumes > mine + 1e-12).sum())
    equal = int((np.abs(volumes - mine) <= 1e-12).sum())
    return larger, equal, len(live)


def _candidate_sets(obs) -> tuple:
    """The candidate set of each buffered object (one set when the observation has no buffer)."""
    return obs.candidates_per_item or (obs.candidates,)


def _candidate_count(obs) -> tuple[int, int]:
    """``(kept, generated)`` valid candidates of one decision, summed over the buffered objects."""
    sets = _candidate_sets(obs)
    kept = sum(int(c.n_valid) for c in sets)
    # A set without a recorded pre-truncation count was not truncated.
    return kept, sum(int(c.n_generated) if c.n_generated >= 0 else int(c.n_valid) for c in sets)
