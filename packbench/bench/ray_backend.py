"""``--backend ray``: the same episode tasks as the local backend, run as Ray tasks.

Each Ray worker process builds its :class:`~packbench.env.core.PackingCore` once (an actor per
worker slot) and plays the episodes it is handed with exactly the code the local backend runs
(:func:`packbench.bench.runner._episode_task`), so results are identical for the same seeds.
Ray is optional: ``pip install packbench[ray]``.
"""

from __future__ import annotations

import os
from typing import Any, Callable

__all__ = ["run_ray"]


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise ImportError("--backend ray needs Ray: pip install 'packbench[ray]' (or pip install ray)") from exc
    return ray


def run_ray(todo: list[tuple[Any, tuple]], on_result: Callable[[Any, Any], None], dataset: str,
            env_overrides: dict, address: str | None = None, n_actors: int | None = None) -> None:
    """Run ``todo`` (``(key, args)`` of ``_episode_task``) on Ray; ``on_result`` as in the local backend."""
    ray = _import_ray()
    from packbench._workers import TaskFailure

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    try:
        @ray.remote
        class EpisodeActor:
            def __init__(self, dataset: str, env_overrides: dict):
                from packbench.bench.runner import _init_worker

                _init_worker(dataset, env_overrides)

            def run(self, *args):
                from packbench.bench.runner import _episode_task

                return _episode_task(*args)

        n = n_actors or max(1, min(len(todo), int(ray.available_resources().get("CPU", os.cpu_count() or 1))))
        actors = [EpisodeActor.remote(dataset, env_overrides) for _ in range(n)]
        pending = list(reversed(todo))
        inflight: dict[Any, tuple[Any, Any]] = {}
        for a in actors:
            if pending:
                key, args = pending.pop()
                inflight[a.run.remote(*args)] = (key, a)
        while inflight:
            ready, _ = ray.wait(list(inflight), num_returns=1)
            ref = ready[0]
            key, actor = inflight.pop(ref)
            try:
                result = ray.get(ref)
            except Exception as exc:  # a crashed actor or a task error: one episode lost, recorded
                result = TaskFailure(key, f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}", "error")
                actor = EpisodeActor.remote(dataset, env_overrides)
            on_result(key, result)
            if pending:
                k2, args = pending.pop()
                inflight[actor.run.remote(*args)] = (k2, actor)
    finally:
        if started_here:
            ray.shutdown()
