"""Checks a plugin author runs on a new method or recipe, the same ones packbench runs on its own.

``check_method`` plays a method on a prepared dataset and asserts the contract every method
must keep: each choice is a valid row of a buffer slot's candidate set (under its mask), the
method is deterministic under a seed, and it says which candidate set it needs. ``check_env``
runs Gymnasium's environment checker on the packing environment of a dataset. Both raise
``AssertionError`` naming what broke, so they work inside any test runner.

Example::

    from packbench.testing import check_method
    check_method(MyHeuristic(action_set="candidates"), "blockout")
"""

from __future__ import annotations

from typing import Any

__all__ = ["check_method", "check_env"]


def _episode_choices(core, method, sequence, seed: int) -> list[tuple[int, int]]:
    """Every ``(slot, row)`` the method chooses in one episode, checked against the masks."""
    core.reset(sequence, seed=seed)
    method.reset(seed)
    picks = []
    while not core.state.done:
        obs = core.observe(method.action_set, with_points=getattr(method, "needs_points", False))
        if core.state.done:
            break
        slot, row = (int(v) for v in method.select(obs))
        sets = obs.candidates_per_item
        assert 0 <= slot < len(sets), f"{method!r}: slot {slot} is not a buffer slot (buffer of {len(sets)})"
        assert 0 <= row < len(sets[slot].mask) and sets[slot].mask[row], (
            f"{method!r}: row {row} of slot {slot} is not a valid candidate (masked or out of range)")
        picks.append((slot, row))
        core.commit(slot, row, obs)
    return picks


def check_method(method: Any, dataset: Any, n_sequences: int = 2, buffer: int = 1, seed: int = 0,
                 env: dict | None = None) -> None:
    """Assert the method contract on a few sequences of ``dataset`` (kinematic physics, fast).

    Args:
        method: an object with ``name``, ``action_set`` (``"candidates"`` or ``"complete"``),
            ``reset(seed)`` and ``select(observation) -> (slot, row)``.
        dataset: a :class:`~packbench.datasets.store.PreparedDataset`, or its name or folder.
        n_sequences: test sequences played (each twice, to check determinism).
        buffer: buffer size K the method is played with.
        seed: seed of the sequences and episodes.
        env: further EnvConfig overrides (nested dict), e.g. ``{"action_space": "inline"}`` for
            a method of an action-space ablation.

    Raises:
        AssertionError: naming the broken part of the contract.
        ValueError: the method cannot act in that environment's action space.
    """
    from packbench.datasets.sequences import generate_sequences
    from packbench.datasets.store import PreparedDataset, load_dataset
    from packbench.env.core import PackingCore
    from packbench.env.episode import episode_seed
    from packbench.env.factory import env_config_for, make_generator

    ds = dataset if isinstance(dataset, PreparedDataset) else load_dataset(dataset)
    assert getattr(method, "action_set", None) in ("candidates", "complete"), (
        f"{method!r}: action_set must be 'candidates' or 'complete', got {getattr(method, 'action_set', None)!r}")
    assert isinstance(getattr(method, "name", None), str), f"{method!r}: needs a str name"
    from packbench.env.action_spaces import check_action_set

    cfg = env_config_for(ds, {**(env or {}), "sim": {**(env or {}).get("sim", {}), "mode": "kinematic"},
                              "buffer_size": buffer})
    check_action_set(method.name, method.action_set, cfg)
    core = PackingCore(ds, cfg)
    try:
        for s in generate_sequences(make_generator(ds)[0], n_sequences, seed, "test"):
            eseed = episode_seed(seed, s.sequence_id)
            first = _episode_choices(core, method, s, eseed)
            again = _episode_choices(core, method, s, eseed)
            assert first, f"{method!r}: placed nothing on sequence {s.sequence_id} of an empty bin"
            assert first == again, f"{method!r}: not deterministic under a seed (sequence {s.sequence_id})"
    finally:
        core.close()


def check_env(dataset: Any, buffer: int = 1) -> None:
    """Gymnasium's ``check_env`` on ``packbench/Packing-v0`` over ``dataset`` (kinematic physics)."""
    from gymnasium.utils.env_checker import check_env as gym_check

    from packbench.env.packing_env import PackingEnv

    env = PackingEnv(dataset=dataset, sim={"mode": "kinematic"}, buffer_size=buffer)
    try:
        gym_check(env, skip_render_check=True)
    finally:
        env.close()
