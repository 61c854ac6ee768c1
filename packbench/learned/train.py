"""``packbench train``: Rainbow training of the placement policy, asynchronous by default.

One call of :func:`train` runs the learner in this process and (``workers >= 1``) one actor
process stepping ``workers`` environments with batched inference (:mod:`.actors`); ``workers=0``
interleaves acting and learning in this process (deterministic; tests, debugging).

What makes learning efficient on a few CPU cores — measured on BlockOut on the shared 2-core dev
machine (``benchmarks/train.py``; validation = 16 held-out sequences under full physics, where the
teacher HM-on-candidates scores 0.515):

* **The learner is the bottleneck**, not the simulator: the actor makes ~117 env steps/s in
  partial mode (4 in-process envs, one batched forward) but the learner does 4.2 updates/s at
  batch 32 with 1024-point clouds. Clouds are therefore subsampled to ``learner_points`` = 256
  inside the learner only (PointNet's max pool is invariant to the subset, and the per-axis
  extreme points are kept so the AABB features stay exact): 7.5 updates/s.
* **Partial simulation** while training: 117 env steps/s vs 16 with full physics, and the
  utilities it teaches match the full test protocol (BLBF: 0.475 both), while kinematic mode
  (221/s) scores physics-free placements ~7 points too high. Validation uses ``eval_sim_mode``
  (full by default).
* **Demonstrations** (DQfD, Hester et al. 2018): a heuristic teacher plays the first
  ``demo_steps`` steps; ``pretrain_updates`` updates (TD + a large-margin loss) run on them
  before the policy acts; the margin loss stays on over a permanent demonstration buffer. After
  3000 teacher steps and 1500 updates (~8 min) the greedy policy scored 0.530 (teacher 0.515);
  the same pretraining without the margin loss scored 0.452. The margin ignores rows that place
  the object exactly like the teacher's row (θ vs θ + π of a symmetric piece): no Q can
  separate identical placements. Longer pretraining overfits (4000 updates on 6000 steps: 0.494).
* **RL after pretraining** dips for ~2500 updates (0.530 -> 0.497) and recovers past the
  pretrained level (0.541 at 6000 updates, 39k env steps, 0.5 h). On 50 test sequences under
  full physics that policy scores 0.522 — HM on candidates
  0.524, HM 0.501, BLBF 0.485. Mixing 25 % teacher episodes into the RL phase
  (``teacher_mix``) showed no measurable gain (0.537 validation after 1.5 h, 0.515 test).
  Validation on 16 sequences is noisy (± 0.01 standard error), hence ``eval_episodes`` = 32.
  Even 32 is too few to select on: on General a 0.75 h run's best-validation checkpoint scored
  0.251 on validation (teacher 0.248) but 0.226 on 100 test sequences, below the policy it
  started from (0.229). The maximum over ~7 evaluations with ± 0.006 standard error is biased
  upward by about as much as the differences it selects on.
* **The teacher should be the dataset's best candidate heuristic**: HM on candidates is best on
  BlockOut (0.532 test) but the weakest candidate heuristic on General (0.218, where MTPE on
  candidates scores 0.230 and BLBF on candidates 0.228). Pick it with ``packbench eval`` on a
  few hundred sequences before training (``--set teacher=mtpe-candidates``).
* **Footprint statistics** (``NetConfig.footprint_features``): six exact heightmap
  numbers per candidate (mean height under its footprint, the gap to ``lz``, the four
  neighbouring strips). Continuing the shipped BlockOut policy with them (zero-initialised
  columns, so it starts as the old policy; 5000 teacher steps, 2000 pretraining updates, then
  RL; 1.35 h, 170k env steps, 22.6k updates) lifted validation from 0.515 (old policy) to
  0.53-0.535, above the teacher's 0.530; on General (teacher MTPE on candidates, 1.0 h, 74k
  steps) from 0.224 to 0.235-0.237 (teacher 0.231). The old features only sampled one
  stride-2 CNN cell at the footprint centre.
* **Selecting a checkpoint in two rounds** (``keep_evals``): validation on 100 sequences in
  partial physics every 1000 updates (~20 s each on BlockOut), keeping every evaluated
  policy; then the top 3-4 on 150-200 *fresh* validation sequences (another seed) under full
  physics, and :func:`export_policy` with ``checkpoint="evals/u..."``. The second round
  removes the upward bias of picking the maximum of many noisy evaluations.
* **Replay ratio** ``replay_ratio`` = sampled transitions per env step (4): the actor is
  throttled to it, so CPU goes to learning. In-process envs beat one process per env on 2
  cores (117 vs 64 steps/s); ``env_kind="process"`` is for larger machines.
* Reward scale 10 (returns in [0, 10], the C51 support), n = 3, and a faster learning rate
  (1e-4) and target copy (every 500 updates) than Atari Rainbow: runs here are 10^4-10^5 updates.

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

from packbench.config import ConfigError, to_dict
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
    """Copy a run's policy to ``dest/<dataset>.{pt,json}`` (default: the shipped
    ``packbench/learned/weights/``).

    Args:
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
