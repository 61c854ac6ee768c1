"""A small supervised process pool: crash isolation and per-task time limits.

Why not ``concurrent.futures``: one segfault in a native library (CoACD, PyBullet) breaks a
``ProcessPoolExecutor`` for every task, and a hung task blocks it forever. Here each worker is a
``spawn``-started process (a ``fork``-started pool hangs once the parent has run CoACD) that runs
one task at a time; the parent knows which task each worker holds, kills a worker whose task
exceeds its limit, replaces a worker that died, and reports that task as failed with the reason.

``workers=0`` runs tasks in the calling process (no isolation; handy in tests and debuggers).

A task whose worker crashed or ran past its limit may be played again (``retries``); one that
raised is not, since the tasks this pool runs (episodes, tuning games) are deterministic and
would raise again. :func:`play_with_retries` holds that rule once for every backend.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import time
import traceback
from dataclasses import dataclass, replace
from multiprocessing.connection import wait
from typing import Any, Callable, Iterable

__all__ = ["TaskFailure", "run_tasks", "play_with_retries", "resolve"]


@dataclass(frozen=True)
class TaskFailure:
    """A task that raised, crashed its worker, or ran past its time limit.

    Attributes:
        key: the task's key.
        reason: one line saying what happened.
        kind: ``"error"`` (the task raised), ``"crash"`` (its worker died) or ``"timeout"``.
        attempts: how many times the task was played (retries included).
    """

    key: Any
    reason: str
    kind: str
    attempts: int = 1


def resolve(fn_path: str) -> Callable:
    """The function named by ``module:function`` (imported in this process)."""
    module, _, attr = fn_path.partition(":")
    return getattr(importlib.import_module(module), attr)


def _task_function(fn_path: str, init_path: str | None, init_args: tuple) -> Callable:
    """``fn(*args)``, or ``fn(init(*init_args), *args)`` with an init function (run here, once)."""
    fn = resolve(fn_path)
    if not init_path:
        return fn
    context = resolve(init_path)(*init_args)
    return lambda *args: fn(context, *args)


def _worker_main(fn_path: str, conn, init_path: str | None, init_args: tuple) -> None:
    fn = _task_function(fn_path, init_path, init_args)
    while True:
        msg = conn.recv()
        if msg is None:
            return
        key, args = msg
        try:
            conn.send(("ok", key, fn(*args)))
        except Exception as exc:  # report, keep serving
            conn.send(("error", key, f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=4)}"))


class _Worker:
    def __init__(self, ctx, fn_path: str, init_path: str | None, init_args: tuple):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(fn_path, child, init_path, init_args), daemon=True)
        self.proc.start()
        child.close()
        self.task: Any = None
        self.started = 0.0

    def give(self, key: Any, args: tuple) -> None:
        self.task, self.started = key, time.monotonic()
        self.conn.send((key, args))

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)
        self.conn.close()


def run_tasks(
    fn_path: str,
    tasks: Iterable[tuple[Any, tuple]],
    on_result: Callable[[Any, Any], None],
    workers: int = 1,
    timeout_s: float | None = None,
    init_path: str | None = None,
    init_args: tuple = (),
    retries: int = 0,
    failure_of: Callable[[Any, Any], TaskFailure | None] | None = None,
    on_retry: Callable[[Any, TaskFailure], None] | None = None,
) -> None:
    """Run ``fn(*args)`` for each ``(key, args)`` and call ``on_result(key, result_or_failure)``.

    Args:
        fn_path: ``"module:function"`` importable in a fresh interpreter.
        tasks: ``(key, args)`` pairs with distinct keys; args must be picklable.
        on_result: called in the parent, in completion order, once per task, with the result
            or a :class:`TaskFailure` (after its retries).
        workers: number of worker processes (0 = in-process, no isolation or time limit).
        timeout_s: per-task wall-clock limit in seconds (None = no limit).
        init_path: optional ``"module:function"`` run once in each worker (with ``init_args``)
            before its tasks; its return value is then passed to every task as its first
            argument (``fn(context, *args)``), e.g. the worker's simulation core.
        init_args: picklable arguments of ``init_path``.
        retries: times a task whose worker crashed or timed out is played again.
        failure_of: turns a result into a failure to retry (see :func:`play_with_retries`).
        on_retry: called before each retry (see :func:`play_with_retries`).
    """

    def run_batch(batch: list, callback: Callable[[Any, Any], None]) -> None:
        _run_once(fn_path, batch, callback, workers, timeout_s, init_path, init_args)

    play_with_retries(run_batch, tasks, on_result, retries, failure_of, on_retry)


def play_with_retries(
    run_batch: Callable[[list, Callable[[Any, Any], None]], None],
    tasks: Iterable[tuple[Any, tuple]],
    on_result: Callable[[Any, Any], None],
    retries: int = 0,
    failure_of: Callable[[Any, Any], TaskFailure | None] | None = None,
    on_retry: Callable[[Any, TaskFailure], None] | None = None,
) -> None:
    """Play ``tasks`` on a backend and play again those that crashed or timed out.

    Args:
        run_batch: the backend: ``run_batch(batch, callback)`` runs ``(key, args)`` pairs and
            calls ``callback(key, result_or_failure)`` once for each (the local pool, Ray).
        tasks: ``(key, args)`` pairs with distinct keys.
        on_result: called once per task with its result, or its last :class:`TaskFailure`
            (``attempts`` counts the plays).
        retries: times a task is played again after a ``"crash"`` or ``"timeout"``; an
            ``"error"`` (the task raised) is final.
        failure_of: turns a returned result into a failure, or None to keep it: a task that
            measured its own time limit (an episode's ``"timeout"`` termination) is retried
            like one the pool stopped.
        on_retry: called with the failure before each replay (for logs).
    """
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    batch = list(tasks)
    args_of = dict(batch)
    attempts: dict[Any, int] = {}
    while batch:
        again: list[Any] = []

        def callback(key: Any, result: Any) -> None:
            attempts[key] = attempts.get(key, 0) + 1
            if failure_of is not None and not isinstance(result, TaskFailure):
                result = failure_of(key, result) or result
            if isinstance(result, TaskFailure):
                result = replace(result, attempts=attempts[key])
                if result.kind != "error" and attempts[key] <= retries:
                    if on_retry is not None:
                        on_retry(key, result)
                    again.append(key)
                    return
            on_result(key, result)

        run_batch(batch, callback)
        batch = [(k, args_of[k]) for k in again]


def _run_once(fn_path: str, tasks: list, on_result: Callable[[Any, Any], None], workers: int,
              timeout_s: float | None, init_path: str | None, init_args: tuple) -> None:
    """One pass over ``tasks`` (see :func:`run_tasks`), without retries."""
    if workers <= 0:
        fn = _task_function(fn_path, init_path, init_args)
        for key, args in tasks:
            try:
                on_result(key, fn(*args))
            except Exception as exc:
                on_result(key, TaskFailure(key, f"{type(exc).__name__}: {exc}", "error"))
        return
    ctx = mp.get_context("spawn")
    pending = list(reversed(tasks))
    pool = [_Worker(ctx, fn_path, init_path, init_args) for _ in range(min(workers, max(1, len(tasks))))]
    try:
        for w in pool:
            if pending:
                w.give(*pending.pop())
        while any(w.task is not None for w in pool):
            busy = [w for w in pool if w.task is not None]
            ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=0.5)
            now = time.monotonic()
            for i, w in enumerate(pool):
                if w.task is None:
                    continue
                result = None
                if w.conn in ready:
                    try:
                        status, key, payload = w.conn.recv()
                        result = payload if status == "ok" else TaskFailure(key, payload.splitlines()[0], "error")
                    except (EOFError, OSError):
                        result = None
                if result is None and (not w.proc.is_alive() or w.proc.sentinel in ready):
                    code = w.proc.exitcode
                    result = TaskFailure(w.task, f"worker process died (exit code {code})", "crash")
                elif result is None and timeout_s is not None and now - w.started > timeout_s:
                    result = TaskFailure(w.task, f"time limit of {timeout_s:g} s exceeded", "timeout")
                if result is None:
                    continue
                key = w.task
                w.task = None
                if isinstance(result, TaskFailure) and result.kind in ("crash", "timeout"):
                    w.kill()
                    pool[i] = w = _Worker(ctx, fn_path, init_path, init_args)
                on_result(key, result)
                if pending:
                    w.give(*pending.pop())
    finally:
        for w in pool:
            try:
                if w.proc.is_alive() and w.task is None:
                    w.conn.send(None)
                    w.proc.join(timeout=2)
            except (OSError, BrokenPipeError):
                pass
            w.kill()
