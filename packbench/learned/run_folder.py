"""The run folder of ``packbench train``: config.json, checkpoints, replay files, metrics.

Layout (``out_dir``)::

    config.json            the TrainConfig (a resume must match it, budgets aside)
    checkpoints/last.*     full learner state (nets, Adam) + TrainCounters, atomic
    checkpoints/best.*     the policy with the best validation utility so far
    checkpoints/evals/u*   every validated policy (``keep_evals``)
    replay.npz, demo.npz   replay memories (when ``save_replay``); else a resume refills them
    metrics.csv            one row per log interval and per validation (TensorBoard if installed)

Paths in ``config.json`` and in the checkpoints are portable (:func:`recorded_config`), so a run
folder names no machine folder. :class:`RunFolder` writes and reads all of it;
:class:`MetricsLog` and :class:`Progress` are the metrics and the progress line.
"""

from __future__ import annotations

import csv
import math
import os
import platform
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable

import numpy as np

from packbench.config import ConfigError, to_dict
from packbench.learned.config import PLACEMENT, RESUMABLE, TrainConfig, TrainCounters, upgrade_record

__all__ = ["RunFolder", "MetricsLog", "Progress", "recorded_config", "local_paths", "PATH_FIELDS", "fmt"]

#: TrainConfig fields that may hold a path (``dataset`` may also be a dataset name)
PATH_FIELDS = ("dataset", "init_from")


def _is_path(key: str, value: str) -> bool:
    if key != "dataset":
        return True
    from packbench.datasets.store import resolve_dataset_path

    return resolve_dataset_path(value) == Path(value).expanduser()  # not a name looked up under the root


def recorded_config(cfg: TrainConfig) -> dict:
    """``cfg`` as a run folder's ``config.json`` and an exported sidecar record it.

    Paths are written as :func:`packbench.paths.portable_path` names them (``<data root>/...``,
    ``packbench/...`` or the bare file name), so no machine folder is written; a dataset name
    stays a name.
    """
    from packbench.paths import portable_path

    d = to_dict(cfg)
    for key in PATH_FIELDS:
        if d.get(key) is not None and _is_path(key, str(d[key])):
            d[key] = portable_path(d[key])
    return d


def local_paths(recorded: dict) -> dict:
    """A recorded config with its path fields as paths on this machine (:func:`~packbench.paths.local_path`)."""
    from packbench.paths import local_path

    return {k: str(local_path(v)) if k in PATH_FIELDS and v is not None else v for k, v in recorded.items()}


def fmt(v: float | None) -> str:
    """A metric for the progress line: four decimals, ``-`` when not measured yet."""
    return "-" if v is None else f"{v:.4f}"


def _buffer_key(network: str, kind: str) -> str:
    """File stem and checkpoint key of a network's buffer: ``replay``/``demo`` for the placement network."""
    return kind if network == PLACEMENT else f"{network}_{kind}"


# --------------------------------------------------------------------------- the folder
class RunFolder:
    """One training run's folder: its ``config.json`` is checked (resume) or written on opening.

    Args:
        path: the folder (created if missing).
        cfg: the run's settings; ``cfg.resume`` allows a folder that already holds a run with
            the same config (budgets and other ``RESUMABLE`` keys aside).
        dataset: the prepared dataset (its name and content hash are recorded with checkpoints).

    Raises:
        ConfigError: the folder holds a run and ``cfg.resume`` is off, or the run's config
            differs in a key a resume must keep (each difference named).
    """

    def __init__(self, path: Path, cfg: TrainConfig, dataset):
        self.path, self.cfg, self.ds = Path(path), cfg, dataset
        self._write_config()

    def _write_config(self) -> None:
        import json

        from packbench._io import atomic_write_json
        from packbench.learned.checkpoint import config_differences

        self.path.mkdir(parents=True, exist_ok=True)
        path = self.path / "config.json"
        record = recorded_config(self.cfg)  # portable paths: no machine folder in the run folder
        if path.exists():
            if not self.cfg.resume:
                raise ConfigError(f"{self.path}: already holds a training run; resume it (--resume) "
                                  "or use another --out")
            # a key the run's record lacks (added to TrainConfig later) ran at its default
            saved = {**recorded_config(type(self.cfg)()), **upgrade_record(json.loads(path.read_text()))}
            mine = {k: v for k, v in record.items() if k not in RESUMABLE}
            diffs = config_differences({k: v for k, v in saved.items() if k not in RESUMABLE}, mine)
            given = to_dict(self.cfg)  # a folder written before records were portable holds paths as given
            diffs = [(k, s, e) for k, s, e in diffs if s != given.get(k)]
            # a nested key only in the saved record is not compared above; a dropped buffer size
            # would silently train without π_s, so K is compared whichever side gives it
            k_saved, k_mine = saved.get("env", {}).get("buffer_size", 1), record.get("env", {}).get("buffer_size", 1)
            if k_saved != k_mine:
                diffs.append(("env.buffer_size", k_saved, k_mine))
            if diffs:
                raise ConfigError(f"{path}: cannot resume with another config: "
                                  + "; ".join(f"{k}: run has {s!r}, asked {e!r}" for k, s, e in diffs))
        atomic_write_json(path, record)

    @property
    def last(self) -> Path:
        """Stem of the full training checkpoint."""
        return self.last_of(self.path)

    @staticmethod
    def last_of(path: Path) -> Path:
        """Stem of the full training checkpoint of the run folder ``path`` (opened or not)."""
        return Path(path) / "checkpoints" / "last"

    @staticmethod
    def has_last(path: Path) -> bool:
        """Whether the run folder ``path`` holds a full training checkpoint (a resume continues from it)."""
        return RunFolder.last_of(path).with_suffix(".json").exists()

    # ------------------------------------------------------------------ records
    def facts(self, counters: TrainCounters, updates: int, val: float | None = None) -> dict:
        """What every checkpoint of the run records besides the weights (JSON-able).

        ``shapes`` is the shape subset the run trains on (env.shapes; with the held-out names when
        it is not ``all``), which an unseen-shape evaluation checks.
        """
        from packbench.config import ShapeSplitConfig, from_dict
        from packbench.datasets.sequences import shape_split_record

        ds = self.ds
        shapes = from_dict(ShapeSplitConfig, self.cfg.env.get("shapes", {}), "TrainConfig.env.shapes")
        return {"dataset": ds.name, "dataset_objects": [o.name for o in ds.objects],
                "shapes": shape_split_record(ds, shapes),
                "dataset_config_hash": ds.config_hash, "val_utility": val, "env_steps": counters.env_steps,
                "updates": int(updates), "train_hours": round(counters.wall_s / 3600.0, 4),
                "sim_mode": self.cfg.sim_mode, "machine": f"{platform.machine()}, {os.cpu_count()} CPUs"}

    def save_policy(self, name: str, net, config: dict, facts: dict) -> None:
        """Weights-only checkpoint ``checkpoints/<name>`` (``best``, ``evals/u0001000``, ...)."""
        from packbench.learned.checkpoint import save_checkpoint

        save_checkpoint(self.path / "checkpoints" / name, net, config, facts)

    def save_last(self, learner, memories: dict, counters: TrainCounters, config: dict) -> None:
        """``checkpoints/last``: learner state, counters and (with ``save_replay``) the replay memories.

        The memories are written first and the checkpoint, which records each one's
        ``steps_added``, last; a resume loads only memories that agree with it.
        """
        from packbench.learned.checkpoint import save_checkpoint

        extra = {"counters": counters.to_dict(), **self.facts(counters, learner.updates)}
        for network, memory in memories.items():
            for kind, buf in memory.buffers().items():
                key = _buffer_key(network, kind)
                if self.cfg.save_replay:
                    buf.save(self.path / f"{key}.npz")
                extra[key] = {"saved": self.cfg.save_replay, "steps_added": buf.steps_added, "pos": buf.pos,
                              "size": len(buf)}
        save_checkpoint(self.last, learner, config, extra)

    # ------------------------------------------------------------------ resume
    def load_last(self, expected: dict) -> tuple[dict, dict, dict]:
        """``(learner state, saved config, extra)`` of ``checkpoints/last``.

        Args:
            expected: the policy config of this environment (a mismatch is an error).
        """
        from packbench.learned.checkpoint import load_checkpoint, read_checkpoint_meta

        state, saved = load_checkpoint(self.last, expected_config=expected)
        return state, saved, read_checkpoint_meta(self.last)["extra"]

    def load_memories(self, memories: dict, extra: dict, log: Callable[[str], None]) -> None:
        """Refill the memories from the replay files that ``extra`` (of ``checkpoints/last``) records.

        A buffer without a file (``save_replay`` off) stays empty and refills as the run goes
        on. If any file is from another moment than the checkpoint (a crash between the two
        writes), none is loaded: replay and demonstrations must stay consistent.
        """
        from packbench.learned.replay import NStepReplay

        files = []
        for network, memory in memories.items():
            for kind, buf in memory.buffers().items():
                key = _buffer_key(network, kind)
                info, path = extra.get(key) or {}, self.path / f"{key}.npz"
                if not info.get("saved") or not path.exists():
                    continue
                if NStepReplay.saved_steps_added(path, buf) != info.get("steps_added"):
                    log(f"[train] {path.name} is from another moment than the checkpoint; refilling the replay")
                    return
                files.append((buf, path))
        for buf, path in files:
            buf.load(path)


# --------------------------------------------------------------------------- metrics
class MetricsLog:
    """metrics.csv (fixed columns, appended; resumed runs continue the file) + TensorBoard.

    Args:
        out: the run folder.
        log: receives the one-line note when TensorBoard is not installed.
    """

    COLUMNS = ("wall_s", "env_steps", "updates", "episodes", "env_steps_per_s", "updates_per_s", "loss",
               "q_taken", "margin_loss", "order_loss", "order_q_taken", "order_margin_loss",
               "recent_utility", "val_utility", "val_teacher", "replay_size",
               "teacher_prob", "suspended", "killed")

    def __init__(self, out: Path, log: Callable[[str], None]):
        self.path = out / "metrics.csv"
        self.columns: tuple[str, ...] | None = None  # the file's header, read at the first write
        self.tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            log("[train] TensorBoard is not installed: metrics go to metrics.csv only "
                "(pip install 'packbench[learned]' installs it)")
            return
        except Exception as exc:  # noqa: BLE001 - a broken install (e.g. a protobuf clash) raises anything
            log(f"[train] TensorBoard cannot be loaded ({type(exc).__name__}: {exc}): metrics go to metrics.csv only")
            return
        self.tb = SummaryWriter(str(out / "tensorboard"))

    def write(self, row: dict) -> None:
        """Append one row (missing columns empty, extra keys ignored) and fsync it.

        Numeric values also go to TensorBoard, at step ``row["env_steps"]``.
        """
        new = not self.path.exists()
        if self.columns is None:
            # A resumed run keeps the header its file was started with (a file from before a
            # column existed stays rectangular; the new column is then not written to it).
            self.columns = self.COLUMNS if new else tuple(self.path.open().readline().strip().split(","))
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: row.get(k, "") for k in self.columns})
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


class Progress:
    """This start's clock (a run's first start or a resume) and what the progress shows.

    What the progress line and metrics.csv show that no checkpoint keeps: the utilities of the
    last 50 non-teacher episodes, the latest losses, the actors' watchdog counts, and the marks
    (time, env steps, updates) that throughput is measured from.

    Args:
        counters: the run's counters when this process started or resumed it (``wall_s`` carries on from
            there).
        updates: the learner's update count then.
        schedule: the run's :class:`~packbench.learned.schedule.Schedule` (teacher share).
    """

    def __init__(self, counters: TrainCounters, updates: int, schedule):
        self.schedule = schedule
        self.recent: deque = deque(maxlen=50)
        self.last: dict[str, Any] = {}
        self.wall0 = float(counters.wall_s)
        self.start = self.mark = (time.monotonic(), counters.env_steps, int(updates))

    def tick(self, counters: TrainCounters) -> float:
        """Set ``counters.wall_s`` to the training seconds over every start and resume up to now; returns it."""
        counters.wall_s = self.wall0 + time.monotonic() - self.start[0]
        return counters.wall_s

    def note_message(self, msg: dict) -> None:
        """Take the episodes and watchdog counts of one actor message."""
        for e in msg["episodes"]:
            if not e.demo:
                self.recent.append(e.utility)
        self.last.update({k: msg["counters"][k] for k in ("suspended", "killed")})

    def note_update(self, metrics: dict[str, float], order: dict[str, float] | None = None) -> None:
        """Take the metrics of one update: π's, and π_s's when the update trained it.

        Args:
            metrics: the placement network's ``loss``, ``q_taken`` (and ``margin_loss`` when the
                update had the term).
            order: the ordering network's metrics of the same update (buffered runs), written as
                ``order_loss``, ``order_q_taken``, ``order_margin_loss``; None leaves them unchanged.
        """
        self.last.update({k: metrics[k] for k in ("loss", "q_taken", "margin_loss") if k in metrics})
        if order is not None:
            self.last.update({f"order_{k}": order[k] for k in ("loss", "q_taken", "margin_loss") if k in order})

    def recent_utility(self) -> float | None:
        """Mean utility of the last 50 episodes the network played (None before the first)."""
        return float(np.mean(self.recent)) if self.recent else None

    @staticmethod
    def _rates(since: tuple[float, int, int], env_steps: int, updates: int) -> tuple[float, float]:
        t, steps, ups = since
        dt = max(time.monotonic() - t, 1e-9)
        return round((env_steps - steps) / dt, 2), round((updates - ups) / dt, 3)

    def session_rates(self, counters: TrainCounters, updates: int) -> tuple[float, float]:
        """(env steps/s, updates/s) since this start or resume (validations and checkpoints included)."""
        return self._rates(self.start, counters.env_steps, updates)

    def row(self, counters: TrainCounters, updates: int, replay_size: int) -> dict:
        """A metrics.csv row now (``wall_s`` ticked; rates since the last :meth:`reset_mark`)."""
        self.tick(counters)
        steps_s, updates_s = self._rates(self.mark, counters.env_steps, updates)
        ru = self.recent_utility()
        return {"wall_s": round(counters.wall_s, 1), "env_steps": counters.env_steps, "updates": int(updates),
                "episodes": counters.episodes, "env_steps_per_s": steps_s, "updates_per_s": updates_s,
                "loss": self.last.get("loss"), "q_taken": self.last.get("q_taken"),
                **{k: self.last.get(k) for k in ("margin_loss", "order_loss", "order_q_taken", "order_margin_loss")},
                "recent_utility": None if ru is None else round(ru, 4), "val_teacher": counters.val_teacher,
                "replay_size": int(replay_size), "teacher_prob": self.schedule.teacher_prob(counters.env_steps),
                "suspended": self.last.get("suspended", 0), "killed": self.last.get("killed", 0),
                # after a demo_anneal ramp no update has the term: its last value would be stale
                **({} if self.schedule.margin_scale(updates) > 0 else {"margin_loss": None, "order_margin_loss": None})}

    def reset_mark(self, counters: TrainCounters, updates: int) -> None:
        """Measure the next rates from now."""
        self.mark = (time.monotonic(), counters.env_steps, int(updates))

    @staticmethod
    def line(row: dict, phase: str, counters: TrainCounters) -> str:
        """The progress line of a row: phase, throughput, utility, loss, validation."""
        return (f"[train] {phase} | env steps {row['env_steps']} ({row['env_steps_per_s']:.1f}/s) | "
                f"updates {row['updates']} ({row['updates_per_s']:.2f}/s) | episode utility "
                f"{fmt(row['recent_utility'])} | loss {fmt(row['loss'])} | val {fmt(counters.val_utility)} "
                f"(best {fmt(counters.best_val)}, teacher {fmt(counters.val_teacher)})")
