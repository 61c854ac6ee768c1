"""``--backend ray``: the same episode tasks as the local backend, run as Ray tasks.

Each Ray worker process builds its :class:`~packbench.env.core.PackingCore` once (an actor per
worker slot, set up by the same init function as a local worker) and plays the episodes it is
handed with exactly the task function the local backend runs, so results are identical for the
same seeds; crashed tasks are retried by the same rule
(:func:`packbench._workers.play_with_retries`).
Ray is optional: ``pip install packbench[ray]``.
"""

from __future__ import annotations

import os
from typing import Any, Callable

__all__ = ["run_ray"]


def run_ray(todo: list[tuple[Any, tuple]], on_result: Callable[[Any, Any], None], init_args: tuple,
            address: str | None = None, n_actors: int | None = None, *, task_path: str, init_path: str,
            retries: int = 0, failure_of: Callable | None = None, on_retry: Callable | None = None) -> None:
    """Run ``todo`` (``(key, args)`` of the task ``task_path``, ``"module:function"``) on Ray.

    Each actor runs ``init_path(*init_args)`` once and passes its return value to every task as
    the first argument; ``on_result``, ``retries``, ``failure_of`` and ``on_retry`` as in the
    local backend (:func:`packbench._workers.run_tasks`).
    """
    from packbench._workers import play_with_retries

    def run_batch(batch: list, callback: Callable[[Any, Any], None]) -> None:
        _run_once(batch, callback, init_args, address, n_actors, task_path, init_path)

    play_with_retries(run_batch, todo, on_result, retries, failure_of, on_retry)


def _run_once(todo: list, on_result: Callable[[Any, Any], None], init_args: tuple, address: str | None,
              n_actors: int | None, task_path: str, init_path: str) -> None:
    from packbench._optional import import_ray

    ray = import_ray()
    from packbench._workers import TaskFailure

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    try:
        @ray.remote
        class EpisodeActor:
            def __init__(self, *init_args):
                from packbench._workers import resolve

                self.context = resolve(init_path)(*init_args)
                self.task = resolve(task_path)

            def run(self, *args):
                return self.task(self.context, *args)

        n = n_actors or max(1, min(len(todo), int(ray.available_resources().get("CPU", os.cpu_count() or 1))))
        actors = [EpisodeActor.remote(*init_args) for _ in range(n)]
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
                actor = EpisodeActor.remote(*init_args)
            on_result(key, result)
            if pending:
                k2, args = pending.pop()
                inflight[actor.run.remote(*args)] = (k2, actor)
    finally:
        if started_here:
            ray.shutdown()
