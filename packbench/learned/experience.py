"""Where the trainer's experience and metrics go.

The synchronous and asynchronous experience sources (:class:`SyncSource` acts in the learner's
process, :class:`AsyncSource` drives the actor process of :mod:`packbench.learned.actors`) and the
run's ``metrics.csv`` / TensorBoard log.
"""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path

__all__ = ["MetricsLog", "SyncSource", "AsyncSource", "fmt"]


def fmt(v: float | None) -> str:
    """A metric for the progress line: four decimals, ``-`` when not measured yet."""
    return "-" if v is None else f"{v:.4f}"


class MetricsLog:
    """metrics.csv (fixed columns, appended; resumed runs continue the file) + TensorBoard."""

    COLUMNS = ("wall_s", "env_steps", "updates", "episodes", "env_steps_per_s", "updates_per_s", "loss",
               "q_taken", "margin_loss", "recent_utility", "val_utility", "val_teacher", "replay_size",
               "teacher_prob", "suspended", "killed")

    def __init__(self, out: Path):
        self.path = out / "metrics.csv"
        self.tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tensorboard"))
        except Exception:  # TensorBoard is optional (ImportError, or a broken install)
            self.tb = None

    def write(self, row: dict) -> None:
        """Append one row (missing columns empty, extra keys ignored) and fsync it.

        Numeric values also go to TensorBoard, at step ``row["env_steps"]``.
        """
        new = not self.path.exists()
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.COLUMNS, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: row.get(k, "") for k in self.COLUMNS})
            f.flush()
            os.fsync(f.fileno())
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and math.isfinite(v) and k not in ("env_steps", "wall_s"):
                    self.tb.add_scalar(k, v, int(row["env_steps"]))

    def close(self) -> None:
        """Flush and close the TensorBoard writer (the CSV is closed after every row)."""
        if self.tb is not None:
            self.tb.close()


# --------------------------------------------------------------------------- experience sources
class SyncSource:
    """Acting in the learner's process: one actor round per poll, the learner's own network."""

    def __init__(self, spec, net):
        from packbench.learned.actors import Actor

        self.actor = Actor(spec, net=net)

    def set(self, teacher_prob: float, allowed_steps: int) -> None:
        """Set the probability that a new episode is the teacher's.

        ``allowed_steps`` is not needed here: the learner calls :meth:`poll` only when no
        update is due, which keeps the replay ratio by itself.
        """
        self.actor.teacher_prob = teacher_prob

    def poll(self, timeout: float) -> list[dict]:
        """Run one actor round and return it as one message (the format of :meth:`AsyncSource.poll`)."""
        a = self.actor
        t, e = a.round()
        return [{"transitions": t, "episodes": e, "next_index": a.next_index, "next_stream": a.next_stream,
                 "counters": {"suspended": a.counters.suspended, "killed": a.counters.killed}}]

    def publish(self, learner) -> None:
        """Nothing to do: the actor acts with the learner's online network itself."""

    def close(self) -> None:
        """Close the actor's environments."""
        self.actor.close()


class AsyncSource:
    """The actor process (:func:`~packbench.learned.actors.actor_main`) and its channels."""

    def __init__(self, spec, learner, base_steps: int):
        import multiprocessing as mp

        from packbench.learned.actors import SharedWeights, actor_main

        ctx = mp.get_context("spawn")
        self.shared = SharedWeights(learner.policy_state_dict(), ctx)
        self.queue, self.stop = ctx.Queue(maxsize=16), ctx.Event()
        self.budget, self.teacher_prob = ctx.Value("q", 0), ctx.Value("d", 0.0)
        self.base = int(base_steps)
        # Not a daemon: the actor may start env-worker processes of its own.
        self.proc = ctx.Process(target=actor_main, name="packbench-actor",
                                args=(spec, self.shared, self.queue, self.stop, self.budget, self.teacher_prob))
        self.proc.start()

    def set(self, teacher_prob: float, allowed_steps: int) -> None:
        """Share the teacher probability and the env-step budget with the actor process.

        Args:
            teacher_prob: probability that a new episode is played by the teacher.
            allowed_steps: environment steps the run may have taken in total; steps taken before
                a resume (``base_steps``) are subtracted, since the actor counts from zero.
        """
        self.teacher_prob.value = float(teacher_prob)
        self.budget.value = int(max(0, allowed_steps - self.base))

    def poll(self, timeout: float) -> list[dict]:
        """Up to 64 actor messages, waiting up to ``timeout`` seconds for the first.

        Each message is ``{"transitions", "episodes", "next_index", "next_stream", "counters",
        "weights_version"}``. An empty list means nothing arrived in time.

        Raises:
            RuntimeError: the actor process has died.
        """
        import queue

        out = []
        try:
            out.append(self.queue.get(timeout=timeout) if timeout > 0 else self.queue.get_nowait())
            while len(out) < 64:
                out.append(self.queue.get_nowait())
        except queue.Empty:
            pass
        if not out and not self.proc.is_alive():
            raise RuntimeError(f"the actor process died (exit code {self.proc.exitcode}); see its traceback above")
        return out

    def publish(self, learner) -> None:
        """Publish the learner's online network to the actor (it pulls at its next round)."""
        self.shared.publish(learner.online.state_dict())

    def close(self) -> None:
        """Stop the actor process: signal, drain the queue up to 15 s, then kill."""
        import queue

        self.stop.set()
        deadline = time.monotonic() + 15.0
        while self.proc.is_alive() and time.monotonic() < deadline:
            try:  # drain, so a put() in flight cannot keep the actor from seeing the stop
                self.queue.get(timeout=0.1)
            except queue.Empty:
                pass
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)
