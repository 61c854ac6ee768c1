"""``packbench train``: Rainbow training of the candidate-Q placement policy (docs/method/training.md).

:func:`train` is one training run, top to bottom in the order of the algorithm (CleanRL's shape):
set up (dataset, run folder, networks, replay memories, resume), then loop — **collect** (actors
step their environments), **store** (replay memories), **sample**, **update** (one
:meth:`~packbench.learned.rainbow.Learner.update`: n-step distributional TD loss + the
demonstration margin loss, one optimiser step, new priorities), **sync** (target network, weights
to the actors), **evaluate** (validation), **checkpoint**, **log**. :func:`load_run_config`
rebuilds the settings of a run to resume it; :func:`export_policy` copies a run's policy to the
layout of the shipped weights (``<dataset name>.{pt,json}``).

The helpers the loop calls are importable modules, each tested alone: the schedule
(:mod:`.schedule`), actors and experience sources (:mod:`.actors`, :mod:`.experience`), replay
memories (:mod:`.replay`), networks (:mod:`.networks`), learner (:mod:`.rainbow`), demonstrations
(:mod:`.demos`), validation (:mod:`.validation`) and the run folder (:mod:`.run_folder`).

Order of a run (units: environment steps, learner updates, wall-clock seconds):

1. the heuristic ``teacher`` plays the first ``demo_steps`` steps (whole episodes), stored in
   the replay and in a permanent demonstration buffer (DQfD, Hester et al. 2018);
2. ``pretrain_updates`` updates on them run before the network acts;
3. the network acts and learns: the actors are throttled to ``replay_ratio`` sampled
   transitions per environment step, receive weights every ``publish_every`` updates, and a
   share ``teacher_mix`` of the episodes is still the teacher's. Throughout (pretraining
   included) every ``margin_every``-th update's loss adds ``demo_weight`` x the large-margin
   loss (``margin`` in return units) over ``demo_batch`` demonstrations, a weight that
   ``demo_anneal`` lets fall to 0 over that many updates after pretraining;
4. every ``eval_every`` updates the greedy policy plays ``eval_episodes`` validation sequences
   (``eval_sim_mode`` physics); the best is kept as ``checkpoints/best``, and with
   ``keep_evals`` every one, for a second selection round on fresh sequences;
5. ``checkpoints/last`` is written every ``checkpoint_every_s`` seconds and on interruption;
   the ``steps`` / ``hours`` budgets are totals over resumes.

With ``workers >= 1`` the learner runs in this process and one actor process steps ``workers``
environments with batched inference (:mod:`.actors`); ``workers=0`` interleaves acting and
learning in this process (deterministic under a fixed seed; tests, debugging). Why this shape:
on a few CPU cores the learner, not the simulator, is the bottleneck, so training acts on
partial physics, gives the learner ``learner_points`` of each cloud, and spends the CPU the
throttle frees on updates; demonstrations let a short run start from the teacher's level. The
measurements behind these defaults are in ``benchmarks/results/training.md``. The run folder's
layout is described in :mod:`.run_folder`.

With a buffer (``env.buffer_size`` K > 1) the ordering policy π_s is trained jointly with π: it
is a second entry of ``memories`` and of the learner (:meth:`~packbench.learned.rainbow.Learner.add_network`,
name ``"order"``; the contract is in :mod:`.rainbow`). The actors let π_s pick the slot (noisy
exploration, like π) and π place it; each step yields a π row and a π_s row sharing the reward,
the loop stores each in its own memory, samples a batch from each, and one update sums their
losses. π_s has demonstrations too: the teacher's picks (its ``teacher_order``) fill π_s's own
demonstration buffer, and its large-margin term keeps the picked slot's Q ahead of every slot
holding another object. Every policy checkpoint (``best``, ``evals/...``) then has π_s beside it as
``<stem>-order.{pt,json}``, as does ``last`` (whose full state holds both networks).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

from packbench._signals import sigterm_interrupts
from packbench.config import ConfigError
from packbench.learned.config import ORDER, PLACEMENT, RESUMABLE, TrainConfig, TrainCounters

__all__ = ["TrainConfig", "train", "load_run_config", "export_policy", "default_run_dir"]

#: seconds until the first progress line (later ones come every ``log_every_s``)
FIRST_LINE_S = 5.0


def default_run_dir(dataset: str) -> Path:
    """``<data root>/runs/<dataset>``: where ``packbench train`` writes without ``--out``."""
    from packbench.paths import data_root

    return data_root() / "runs" / Path(str(dataset)).name


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def train(cfg: TrainConfig, out_dir: str | os.PathLike | None = None,
          log: Callable[[str], None] | None = None) -> dict:
    """Train the placement policy (with a buffer, π_s jointly); returns a summary (counters, rates, best validation).

    Args:
        cfg: the run's settings.
        out_dir: run folder (default :func:`default_run_dir`); must be empty or, with
            ``cfg.resume``, hold the run to continue.
        log: receives progress lines (default: stderr).

    Raises:
        ConfigError: resuming with a config that differs in a non-budget key, a folder that
            already holds a run without ``resume``, or an environment training cannot use.
    """
    import torch

    from packbench.config import to_dict, with_overrides
    from packbench.datasets.store import load_dataset
    from packbench.env.factory import env_config_for
    from packbench.learned.actors import CloudProvider
    from packbench.learned.checkpoint import load_checkpoint
    from packbench.learned.demos import same_cloud, same_placement
    from packbench.learned.experience import start_source
    from packbench.learned.networks import widen_state_dict
    from packbench.learned.policy import policy_config
    from packbench.learned.rainbow import DemoLoss, Learner, RainbowConfig
    from packbench.learned.replay import order_memory, placement_memory
    from packbench.learned.run_folder import MetricsLog, Progress, RunFolder, fmt
    from packbench.learned.schedule import Schedule
    from packbench.learned.validation import Validator

    log = log or _stderr
    torch.set_num_threads(max(1, cfg.torch_threads))

    # ================================================================ set up
    # Dataset and training environment (the training physics is cfg.env's sim.mode).
    ds = load_dataset(cfg.dataset)
    env_cfg = env_config_for(ds, cfg.env)
    expected = policy_config(env_cfg)  # what every checkpoint this run reads must match
    path = Path(out_dir if out_dir is not None else default_run_dir(cfg.dataset)).expanduser().resolve()
    resuming = cfg.resume and RunFolder.has_last(path)
    if cfg.resume and not resuming:
        log(f"[train] --resume: {path} holds no checkpoints/last (stopped before its first checkpoint, or a new "
            f"folder); the run starts from the beginning")
    # --init-from seeds a run without a checkpoint of its own; one that does not fit is refused
    # before the run folder is written, so the same --out can be used again
    init = load_checkpoint(cfg.init_from, expected_config=expected) if cfg.init_from and not resuming else None
    run = RunFolder(path, cfg, ds)
    schedule = Schedule(cfg)

    # Networks: fresh, as the resumed run saved them, or from --init-from (widened if older).
    resumed = run.load_last(expected) if resuming else None  # (state, config, extra)
    if resumed is not None and ("order_net" in resumed[1]) != (env_cfg.buffer_size > 1):
        trained = "with π_s (env.buffer_size > 1)" if "order_net" in resumed[1] else "without π_s (env.buffer_size 1)"
        raise ConfigError(f"{run.last}.json: the run was trained {trained}; resume it with the same "
                          f"env.buffer_size, not {env_cfg.buffer_size}")
    net_cfg = _network_config(cfg, env_cfg, resumed=None if resumed is None else resumed[1],
                              init=None if init is None else init[1])
    rainbow = with_overrides(RainbowConfig(lr=cfg.lr, batch_size=cfg.batch_size, n_step=cfg.n_step,
                                           target_update=cfg.target_update), cfg.rainbow)
    demo_loss = DemoLoss(cfg.demo_weight, cfg.margin, same_placement) if cfg.teacher else None
    learner = Learner(net_cfg, rainbow, demo=demo_loss)
    config = {**policy_config(env_cfg, net_cfg), "rainbow": to_dict(rainbow)}  # saved with every checkpoint
    order_cfg = None
    if env_cfg.buffer_size > 1:  # π_s, trained jointly with π in the same updates
        order_cfg = _order_network_config(cfg, env_cfg, net_cfg, resumed=None if resumed is None else resumed[1])
        order_demo = DemoLoss(cfg.demo_weight, cfg.margin, same_cloud) if cfg.teacher else None
        learner.add_network(ORDER, *_order_networks(order_cfg), demo=order_demo)
        config["order_net"] = to_dict(order_cfg)

    # Replay memories, one per trained network, each a replay + demonstrations (the teacher's rows).
    provider = CloudProvider(ds, cfg.learner_points, seed=cfg.seed + 2)
    memories = {PLACEMENT: placement_memory(cfg, rainbow, env_cfg, provider)}
    if order_cfg is not None:
        memories[ORDER] = order_memory(cfg, rainbow, env_cfg, provider)
    place = memories[PLACEMENT]

    # Resume: learner state, counters and replay files; or start from --init-from's weights.
    counters = TrainCounters()
    if resumed is not None:
        state, _, extra = resumed
        learner.load_state_dict(state)
        counters = TrainCounters.from_dict(extra["counters"])
        run.load_memories(memories, extra, log)
        log(f"[train] resumed {run.path} at env step {counters.env_steps}, update {learner.updates}, "
            f"replay {len(place.replay)}")
    elif init is not None:
        weights = widen_state_dict(init[0]["online"] if "online" in init[0] else init[0], learner.online)
        learner.online.load_state_dict(weights)
        learner.target.load_state_dict(weights)
        log(f"[train] initialised from {cfg.init_from}" + ("" if order_cfg is None else " (π only; π_s starts fresh)"))

    log(f"[train] {ds.name} ({_shapes_line(run.facts(counters, learner.updates)['shapes'], len(ds.objects))}) "
        f"-> {run.path}: {schedule.describe()}")
    validator = Validator(ds, cfg.env, cfg)
    metrics = MetricsLog(run.path, log)
    progress = Progress(counters, learner.updates, schedule)  # this start's clock and throughput marks
    source = None
    try:
        source = start_source(cfg, str(ds.root), cfg.env, to_dict(net_cfg), learner,
                              counters.next_stream, counters.next_index, counters.env_steps,
                              None if order_cfg is None else to_dict(order_cfg))
        if cfg.teacher and counters.val_teacher is None and cfg.eval_episodes > 0:
            log(f"[train] validating the teacher {cfg.teacher} on {cfg.eval_episodes} sequences "
                f"({cfg.eval_sim_mode} physics) ...")
            counters.val_teacher = validator.teacher()
            log(f"[train] teacher {cfg.teacher} validation utility {counters.val_teacher:.4f}")
            progress.reset_mark(counters, learner.updates)  # the first line's rates: the loop's, not this
        next_log, last_checkpoint = time.monotonic() + min(cfg.log_every_s, FIRST_LINE_S), time.monotonic()
        interrupted = False

        # ============================================================ the loop
        restore_term = sigterm_interrupts()  # kill / a scheduler's time limit stops like Ctrl-C: checkpoint
        try:
            while schedule.budget_left(counters.env_steps, progress.tick(counters)):
                # ---- collect: actors step their environments, throttled to the replay ratio
                source.set(schedule.teacher_prob(counters.env_steps), schedule.steps_allowed(learner.updates))
                learn = schedule.update_due(counters.env_steps, learner.updates, len(place.replay))
                if cfg.workers:  # the actor process runs on; wait for it only when there is nothing to learn
                    messages = source.poll(0.0 if learn else 0.05)
                else:  # in this process: act or learn, never both in one iteration
                    messages = [] if learn else source.poll(0.0)

                # ---- store: each network's rows in its own replay memory
                for msg in messages:
                    for network, rows in msg["rows"].items():
                        for transition in rows:
                            memories[network].add(transition)
                    counters.env_steps += len(msg["rows"][PLACEMENT])
                    counters.episodes += len(msg["episodes"])
                    counters.next_index = max(counters.next_index, int(msg["next_index"]))
                    counters.next_stream = max(counters.next_stream, int(msg["next_stream"]))
                    progress.note_message(msg)

                if learn:
                    # ---- sample: a prioritised batch per network, demonstrations when the margin is due
                    batches = {name: m.replay.sample(cfg.batch_size, learner.beta()) for name, m in memories.items()
                               if len(m.replay)}
                    demos = {name: m.demo.sample(cfg.demo_batch, beta=1.0) for name, m in memories.items()
                             if m.demo is not None and len(m.demo) >= cfg.demo_batch
                             and schedule.margin_due(learner.updates)}

                    # ---- update: the whole loss (TD + margin), one optimiser step, new priorities
                    result = learner.update(batches, demos, demo_scale=schedule.margin_scale(learner.updates))
                    for name, batch in batches.items():
                        memories[name].replay.update_priorities(batch.indices, result.priorities[name])
                    counters.margin_updates += int(bool(demos))
                    progress.note_update(result.metrics[PLACEMENT], result.metrics.get(ORDER))

                    # ---- sync: target network, and fresh weights for the actors
                    learner.sync_target()
                    if learner.updates % max(1, cfg.publish_every) == 0:
                        source.publish(learner)

                # ---- evaluate: the greedy policy on the validation sequences; the best is kept
                if schedule.eval_due(learner.updates, counters.last_eval_updates):
                    _validate(validator, learner, counters, run, config, log)
                    metrics.write({**progress.row(counters, learner.updates, len(place.replay)),
                                   "val_utility": counters.val_utility})

                # ---- checkpoint: the full state, atomically, every checkpoint_every_s
                if time.monotonic() >= last_checkpoint + cfg.checkpoint_every_s:
                    _save_last(run, learner, memories, counters, config)
                    last_checkpoint = time.monotonic()

                # ---- log: metrics.csv row and progress line
                if time.monotonic() >= next_log:
                    row = progress.row(counters, learner.updates, len(place.replay))
                    metrics.write(row)
                    log(progress.line(row, schedule.phase(counters.env_steps, learner.updates), counters))
                    progress.reset_mark(counters, learner.updates)
                    next_log = time.monotonic() + cfg.log_every_s
        except KeyboardInterrupt:
            interrupted = True
            log("[train] interrupted: writing a checkpoint")
        finally:
            restore_term()

        # ============================================================ finish
        if (not interrupted and cfg.eval_episodes > 0 and learner.updates > 0
                and counters.last_eval_updates != learner.updates):
            _validate(validator, learner, counters, run, config, log)
            metrics.write({**progress.row(counters, learner.updates, len(place.replay)),
                           "val_utility": counters.val_utility})
        progress.tick(counters)
        _save_last(run, learner, memories, counters, config)
        metrics.write(progress.row(counters, learner.updates, len(place.replay)))
        steps_s, updates_s = progress.session_rates(counters, learner.updates)
        log(f"[train] {'stopped' if interrupted else 'done'}: {counters.env_steps} env steps, "
            f"{learner.updates} updates, {counters.episodes} episodes, {counters.wall_s:.0f} s "
            f"(since this start {steps_s:.1f} env steps/s, {updates_s:.2f} updates/s); best validation "
            f"{fmt(counters.best_val)}, teacher {fmt(counters.val_teacher)}{schedule.no_update_note(learner.updates)}")
        return {"out_dir": str(run.path), "dataset": ds.name, "env_steps": counters.env_steps,
                "updates": learner.updates, "episodes": counters.episodes, "wall_s": round(counters.wall_s, 1),
                "env_steps_per_s": steps_s, "updates_per_s": updates_s,
                "recent_utility": progress.recent_utility(), "val_utility": counters.val_utility,
                "best_val": counters.best_val, "val_teacher": counters.val_teacher, "interrupted": interrupted,
                "checkpoint": str(run.last)}
    finally:
        if source is not None:
            source.close()
        validator.close()
        metrics.close()


def _network_config(cfg: TrainConfig, env_cfg, resumed: dict | None, init: dict | None):
    """The placement network's NetConfig, from the saved config of a resumed run or ``init_from``, or fresh.

    Fresh: sized for the environment (container, Δh, points, N, support up to the reward
    scale), seeded by ``cfg.seed``, with ``cfg.net`` on top. A resumed run's is used as saved.
    An ``init_from`` checkpoint's keeps its widths but takes this run's footprint switch and
    seed (:func:`~packbench.learned.networks.widen_state_dict` then fits its weights).
    """
    from packbench.config import to_dict
    from packbench.learned.networks import NetConfig

    if resumed is not None:
        return NetConfig.from_dict(resumed["net"])
    fresh = NetConfig.from_dict({**to_dict(NetConfig(container=env_cfg.container, dh=env_cfg.dh,
                                                     n_points=env_cfg.n_points, n_candidates=env_cfg.n_candidates,
                                                     v_max=float(env_cfg.reward_scale), seed=cfg.seed)), **cfg.net})
    if init is None:
        return fresh
    return NetConfig.from_dict({**init["net"], "footprint_features": fresh.footprint_features, "seed": cfg.seed})


def _order_network_config(cfg: TrainConfig, env_cfg, net_cfg, resumed: dict | None):
    """π_s's OrderNetConfig: as a resumed run saved it, or sized for the environment and π's support.

    Fresh: the environment's container, Δh, points and K; the placement network's atoms and
    support bounds (one Rainbow update serves both); seed ``cfg.seed + 7``; ``cfg.order_net`` on top.
    """
    from packbench.config import to_dict
    from packbench.learned.ordering import OrderNetConfig

    if resumed is not None:
        if "order_net" not in resumed:
            raise ConfigError("checkpoints/last: a buffered run's checkpoint lacks the ordering network 'order_net'")
        return OrderNetConfig.from_dict(resumed["order_net"])
    base = OrderNetConfig(container=env_cfg.container, dh=env_cfg.dh, n_points=env_cfg.n_points,
                          buffer_size=env_cfg.buffer_size, atoms=net_cfg.atoms, v_min=net_cfg.v_min,
                          v_max=net_cfg.v_max, seed=cfg.seed + 7)
    return OrderNetConfig.from_dict({**to_dict(base), **cfg.order_net})


def _order_networks(order_cfg):
    """(online, target) copies of π_s, equal weights; the target's noise seeded one higher."""
    import dataclasses

    from packbench.learned.ordering import OrderQNet

    online = OrderQNet(order_cfg)
    target = OrderQNet(dataclasses.replace(order_cfg, seed=order_cfg.seed + 1))
    target.load_state_dict(online.state_dict())
    return online, target


def _save_policy(run, name: str, learner, config: dict, facts: dict) -> None:
    """Policy checkpoint ``checkpoints/<name>`` of π and, when trained, π_s beside it as ``<name>-order``."""
    from packbench.learned.ordering import OrderNetConfig, order_config, order_weights_path

    run.save_policy(name, learner.online, config, facts)
    if ORDER in learner.nets:
        order_cfg = OrderNetConfig.from_dict(config["order_net"])
        run.save_policy(order_weights_path(name).as_posix(), learner.nets[ORDER].online,
                        order_config({k: v for k, v in config.items() if k != "order_net"}, order_cfg), facts)


def _save_last(run, learner, memories: dict, counters: TrainCounters, config: dict) -> None:
    """``checkpoints/last`` (full state) and, when π_s is trained, its weights as ``last-order``."""
    run.save_last(learner, memories, counters, config)
    if ORDER in learner.nets:
        from packbench.learned.checkpoint import save_checkpoint
        from packbench.learned.ordering import OrderNetConfig, order_config, order_weights_path

        order_cfg = OrderNetConfig.from_dict(config["order_net"])
        save_checkpoint(order_weights_path(run.last), learner.nets[ORDER].online,
                        order_config({k: v for k, v in config.items() if k != "order_net"}, order_cfg),
                        run.facts(counters, learner.updates))


def _validate(validator, learner, counters: TrainCounters, run, config: dict, log: Callable[[str], None]) -> None:
    """Validate the greedy policy (π_s & π with a buffer); keep it as ``best`` (and ``evals/u<updates>``)."""
    from packbench.learned.run_folder import fmt

    t = time.monotonic()
    val = validator.network(learner.online, learner.nets[ORDER].online if ORDER in learner.nets else None)
    counters.val_utility, counters.last_eval_updates = val, learner.updates
    best = counters.best_val is None or val > counters.best_val
    facts = run.facts(counters, learner.updates, val)
    if best:
        counters.best_val = val
        _save_policy(run, "best", learner, config, facts)
    if run.cfg.keep_evals:
        _save_policy(run, f"evals/u{learner.updates:07d}", learner, config, facts)
    log(f"[train] validation utility {val:.4f} at update {learner.updates} "
        f"({'new best' if best else 'best ' + fmt(counters.best_val)}; teacher {fmt(counters.val_teacher)}) "
        f"[{time.monotonic() - t:.1f} s]")


def load_run_config(run_dir: str | os.PathLike, **overrides: Any) -> TrainConfig:
    """The :class:`TrainConfig` of the run in ``run_dir``, set to resume (what ``--resume`` needs).

    Recorded paths are turned back into paths on this machine (:func:`packbench.paths.local_path`).
    A dataset outside the data root is recorded by its folder name only: give it again as
    ``dataset=PATH`` (refused unless it is recorded the same way).

    Args:
        run_dir: a folder written by :func:`train`.
        overrides: new values of resumable keys (budgets, workers, logging; see
            ``RESUMABLE``), e.g. ``hours=4``, and ``dataset`` as above; any other key only with
            the value the run has (a repeated command line).

    Raises:
        ConfigError: no run there, or an override that changes a key a resume must keep.
    """
    import json

    from packbench.config import deep_merge, flatten, to_dict
    from packbench.learned.config import upgrade_record
    from packbench.learned.run_folder import local_paths, recorded_config

    path = Path(run_dir).expanduser() / "config.json"
    if not path.exists():
        raise ConfigError(f"{path}: no training run to resume here")
    saved = upgrade_record(json.loads(path.read_text()))
    overrides = upgrade_record(overrides)
    here = local_paths(saved)
    # compared key by dotted key: a repeated --set env.dg=1 agrees with a run whose env has more
    recorded = flatten({**to_dict(TrainConfig()), **here})
    kept = {k: v for k, v in overrides.items() if k not in set(RESUMABLE) - {"init_from"} and k != "dataset"}
    bad = sorted(k for k, v in flatten(kept).items() if v != recorded.get(k))
    if bad:
        hint = (" (a resumed run continues from its checkpoints/last; --init-from starts a new run)"
                if "init_from" in bad else "")
        changeable = ", ".join(k for k in RESUMABLE if k not in ("init_from", "resume"))
        raise ConfigError(f"{path}: a resumed run keeps its config; cannot change {', '.join(bad)}{hint} "
                          f"(changeable: {changeable})")
    cfg = TrainConfig.from_dict({**deep_merge(here, overrides), "resume": True})
    if "dataset" in overrides and recorded_config(cfg)["dataset"] != saved["dataset"]:
        raise ConfigError(f"{path}: the run was trained on dataset {saved['dataset']!r}, not {overrides['dataset']!r}")
    return cfg


def export_policy(run_dir: str | os.PathLike, dest: str | os.PathLike | None = None,
                  checkpoint: str | None = None, log=None) -> tuple[Path, Path]:
    """Copy a run's policy to ``dest/<name>.{pt,json}`` (and a buffered run's π_s to ``dest/<name>-order``).

    ``<name>`` is :func:`~packbench.learned.policy.weights_name`: the dataset's name, or
    ``<dataset>-<action space>`` for a run trained in another action space than the candidates.

    Args:
        run_dir: the training run folder.
        dest: output folder (default: the shipped ``packbench/learned/weights/``).
        checkpoint: which one, relative to the run's ``checkpoints/`` folder: ``"best"``,
            ``"last"`` or a kept evaluation such as ``"evals/u0008000"`` (chosen in a second,
            larger selection round). Default: the best by validation utility, else the last
            (said through ``log``).
        log: callable for that message (default: standard error).

    Raises:
        FileNotFoundError: no such checkpoint in the run.
        CheckpointError: the checkpoint records no dataset name.
    """
    import json

    from packbench.learned.checkpoint import CheckpointError, load_checkpoint, read_checkpoint_meta, save_checkpoint
    from packbench.learned.networks import CandidateQNet, NetConfig
    from packbench.learned.policy import WEIGHTS_DIR, weights_name
    from packbench.learned.run_folder import local_paths, recorded_config
    from packbench.paths import portable_path

    run = Path(run_dir).expanduser().resolve()
    recorded = json.loads((run / "config.json").read_text())
    if checkpoint is None:
        checkpoint = "best" if (run / "checkpoints" / "best.json").exists() else "last"
        if checkpoint == "last":
            (log or _stderr)(
                f"export: {run} has no validated best checkpoint (eval_episodes 0, or stopped before its first "
                f"validation); exporting checkpoints/last")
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
    # a policy of another action space ships under its own name (<dataset>-inline), never the main one
    out = Path(dest or WEIGHTS_DIR) / weights_name(extra["dataset"], saved.get("env", {}).get("action_space",
                                                                                            "candidates"))
    if recorded.get("env", {}).get("buffer_size", 1) > 1:  # π_s ships beside π
        from packbench.learned.ordering import OrderNetConfig, OrderQNet, order_weights_path

        order_stem = order_weights_path(stem)
        if not order_stem.with_suffix(".json").exists():
            raise FileNotFoundError(f"{order_stem}.json: the buffered run's ordering weights are missing")
        order_state, order_saved = load_checkpoint(order_stem)
        order_net = OrderQNet(OrderNetConfig.from_dict(order_saved["net"]))
        order_net.load_state_dict(order_state["online"] if "online" in order_state else order_state)
        order_extra = {**dict(read_checkpoint_meta(order_stem).get("extra", {})),
                       "exported_from": portable_path(order_stem), "train_config": recorded}
        save_checkpoint(order_weights_path(out), order_net, order_saved, order_extra)
    return save_checkpoint(out, net, saved, extra)


def _shapes_line(shapes: dict, n_objects: int) -> str:
    """``8 objects`` or ``6 of 8 objects: the seen shapes, held out A, B`` for the start line."""
    if shapes["subset"] == "all":
        return f"{n_objects} objects"
    return (f"{shapes['n_shapes']} of {n_objects} objects: the {shapes['subset']} shapes, held out "
            f"{', '.join(shapes['held_out'])}")
