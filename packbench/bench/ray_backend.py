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


def run_ray(todo: list[tuple[Any, tuple]], on_result: Callable[[Any, Any], None], dataset: str,
            env_overrides: dict, address: str | None = None, n_actors: int | None = None, *,
            task_path: str, init_path: str) -> None:
    """Run ``todo`` on Ray: ``(key, args)`` pairs of the task ``task_path`` (``"module:function"``).

    Each actor runs ``init_path(dataset, env_overrides)`` once; ``on_result`` is called as in the
    local backend (:func:`packbench._workers.run_tasks`).
    """
    from packbench._optional import import_ray

    ray = import_ray()
    from packbench._workers import TaskFailure

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    try:
        @ray.remote
        class EpisodeActor:
            def __init__(self, dataset: str, env_overrides: dict):
                from packbench._workers import resolve

                resolve(init_path)(dataset, env_overrides)
                self.task = resolve(task_path)

            def run(self, *args):
                return self.task(*args)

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
