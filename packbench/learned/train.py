"""``packbench train``: Rainbow training of the candidate-Q placement policy (docs/method/training.md).

:func:`train` runs one training run into a run folder; :func:`load_run_config` rebuilds the
settings of a run to resume it; :func:`export_policy` copies a run's policy to the layout of the
shipped weights (``<dataset name>.{pt,json}``). The loop itself is
:class:`~packbench.learned.trainer.Trainer`.

Order of a run (units: environment steps, learner updates, wall-clock seconds):

1. the heuristic ``teacher`` plays the first ``demo_steps`` steps (whole episodes), stored in
   the replay and in a permanent demonstration buffer (DQfD, Hester et al. 2018);
2. ``pretrain_updates`` Rainbow updates on them run before the network acts;
3. the network acts and learns: the actor is throttled to ``replay_ratio`` sampled
   transitions per environment step, receives weights every ``publish_every`` updates, and a
   share ``teacher_mix`` of the episodes is still the teacher's. Throughout (pretraining
   included) every ``margin_every``-th update is followed by an Adam step on the large-margin
   loss (``margin`` in return units, weight ``demo_weight``) over ``demo_batch`` demonstrations;
4. every ``eval_every`` updates the greedy policy plays ``eval_episodes`` validation sequences
   (``eval_sim_mode`` physics); the best is kept as ``checkpoints/best``, and with
   ``keep_evals`` every one, for a second selection round on fresh sequences;
5. ``checkpoints/last`` is written every ``checkpoint_every_s`` seconds and on interruption;
   the ``steps`` / ``hours`` budgets are totals over resumes.

With ``workers >= 1`` the learner runs in this process and one actor process steps ``workers``
environments with batched inference (:mod:`.actors`); ``workers=0`` interleaves acting and
learning in this process (deterministic; tests, debugging). Why this shape: on a few CPU cores
the learner, not the simulator, is the bottleneck, so training acts on partial physics, gives
the learner ``learner_points`` of each cloud, and spends the CPU the throttle frees on updates;
demonstrations let a short run start from the teacher's level. The measurements behind these
defaults are in ``benchmarks/results/training.md``.

Run folder (``out_dir``)::

    config.json            the TrainConfig (a resume must match it, budgets aside)
    checkpoints/last.*     full learner state (nets, Adam, counters) + run counters, atomic
    checkpoints/best.*     the policy with the best validation utility so far
    replay.npz, demo.npz   replay memories (when ``save_replay``); else a resume refills them
    metrics.csv            one row per log interval and per evaluation (TensorBoard if installed)
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Callable

from packbench.config import ConfigError
from packbench.learned.config import RESUMABLE, TrainConfig

__all__ = ["TrainConfig", "train", "load_run_config", "export_policy", "default_run_dir"]

def default_run_dir(dataset: str) -> Path:
    """``<data root>/runs/<dataset>``: where ``packbench train`` writes without ``--out``."""
    from packbench.paths import data_root

    return data_root() / "runs" / Path(str(dataset)).name


def train(cfg: TrainConfig, out_dir: str | os.PathLike | None = None,
          log: Callable[[str], None] | None = None) -> dict:
    """Train the placement policy; returns a summary dict (counters, throughput, best validation).

    Args:
        cfg: the run's settings.
        out_dir: run folder (default :func:`default_run_dir`); must be empty or, with
            ``cfg.resume``, hold the run to continue.
        log: receives progress lines (default: stderr).

    Raises:
        ConfigError: resuming with a config that differs in a non-budget key, or a folder that
            already holds a run without ``resume``.
    """
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    out = Path(out_dir) if out_dir is not None else default_run_dir(cfg.dataset)
    from packbench.learned.trainer import Trainer

    trainer = Trainer(cfg, out.expanduser().resolve(), log)
    try:
        return trainer.run()
    finally:
        trainer.close()


def load_run_config(run_dir: str | os.PathLike, **overrides: Any) -> TrainConfig:
    """The :class:`TrainConfig` of the run in ``run_dir``, set to resume (what ``--resume`` needs).

    Recorded paths are turned back into paths on this machine (:func:`packbench.paths.local_path`).
    A dataset outside the data root is recorded by its folder name only: give it again as
    ``dataset=PATH`` (refused unless it is recorded the same way).

    Args:
        run_dir: a folder written by :func:`train`.
        overrides: new values of resumable keys only (budgets, workers, logging; see
            ``RESUMABLE``), e.g. ``hours=4``, and ``dataset`` as above.

    Raises:
        ConfigError: no run there, or an override of a key a resume must keep.
    """
    import json

    from packbench.learned.trainer import local_paths, recorded_config

    path = Path(run_dir).expanduser() / "config.json"
    if not path.exists():
        raise ConfigError(f"{path}: no training run to resume here")
    saved = json.loads(path.read_text())
    bad = sorted(set(overrides) - set(RESUMABLE) - {"dataset"})
    if bad:
        raise ConfigError(f"{path}: a resumed run keeps its config; cannot change {', '.join(bad)} "
                          f"(changeable: {', '.join(RESUMABLE)})")
    cfg = TrainConfig.from_dict({**local_paths(saved), **overrides, "resume": True})
    if "dataset" in overrides and recorded_config(cfg)["dataset"] != saved["dataset"]:
        raise ConfigError(f"{path}: the run was trained on dataset {saved['dataset']!r}, not {overrides['dataset']!r}")
    return cfg


def export_policy(run_dir: str | os.PathLike, dest: str | os.PathLike | None = None,
                  checkpoint: str | None = None) -> tuple[Path, Path]:
    """Copy a run's policy to ``dest/<dataset>.{pt,json}``.

    Args:
        run_dir: the training run folder.
        dest: output folder (default: the shipped ``packbench/learned/weights/``).
        checkpoint: which one, relative to the run's ``checkpoints/`` folder: ``"best"``,
            ``"last"`` or a kept evaluation such as ``"evals/u0008000"`` (chosen in a second,
            larger selection round). Default: the best by validation utility, else the last.

    Raises:
        FileNotFoundError: no such checkpoint in the run.
        CheckpointError: the checkpoint records no dataset name.
    """
    import json

    from packbench.learned.checkpoint import CheckpointError, load_checkpoint, read_checkpoint_meta, save_checkpoint
    from packbench.learned.networks import CandidateQNet, NetConfig
    from packbench.learned.policy import WEIGHTS_DIR
    from packbench.learned.trainer import local_paths, recorded_config
    from packbench.paths import portable_path

    run = Path(run_dir).expanduser().resolve()
    recorded = json.loads((run / "config.json").read_text())
    if checkpoint is None:
        checkpoint = "best" if (run / "checkpoints" / "best.json").exists() else "last"
    stem = run / "checkpoints" / checkpoint
    if not stem.with_suffix(".json").exists():
        raise FileNotFoundError(f"{stem}.json: no such checkpoint in the run {run}")
    state, saved = load_checkpoint(stem)
    meta = read_checkpoint_meta(stem)
    net = CandidateQNet(NetConfig.from_dict(saved["net"]))
    net.load_state_dict(state["online"] if "online" in state else state)
    extra = dict(meta.get("extra", {}))
    if not extra.get("dataset"):
        raise CheckpointError(f"{stem}.json: records no dataset name, so the export has no file name")
    # a config.json written before runs recorded portable paths may still name machine folders
    recorded = recorded_config(TrainConfig.from_dict(local_paths(recorded)))
    extra.update({"exported_from": portable_path(stem), "train_config": recorded})
    return save_checkpoint(Path(dest or WEIGHTS_DIR) / extra["dataset"], net, saved, extra)
