"""Training throughput on this machine: actor env steps/s, learner updates/s, replay memory.

Prints three tables:

1. **Actor**: env steps/s of :class:`packbench.learned.actors.Actor` (noisy-net batched
   inference, random weights, so episodes are random-policy long) with ``--envs`` environments,
   per simulation mode (partial, kinematic, full) and per worker placement (``local``: inside
   the actor's process; ``process``: one process per environment).
2. **Learner**: Rainbow updates/s at batch 32 and 16, with the full 1024-point clouds and with
   the learner-side subsample (``--learner-points``), on a replay filled by the actor (so the
   candidate counts are real), without and with the DQfD margin term in the update.
3. **Replay**: bytes of a 10^5-transition replay with the cloud provider (what training uses)
   and with float16 clouds stored.

Usage (a prepared dataset is needed; single-threaded torch, as in training)::

    python benchmarks/train.py --dataset blockout --seconds 20
"""

from __future__ import annotations

import argparse
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402


def actor_rate(ds_root: str, mode: str, kind: str, envs: int, seconds: float) -> tuple[float, float, list]:
    """Env steps/s and inference share of an Actor over ``seconds`` (after one warm-up round)."""
    from packbench.config import to_dict
    from packbench.learned.actors import Actor, ActorSpec
    from packbench.learned.networks import NetConfig

    spec = ActorSpec(dataset=ds_root, env_overrides={"sim": {"mode": mode}}, net=to_dict(NetConfig()),
                     n_envs=envs, env_kind=kind, teacher=None)
    actor = Actor(spec)
    trans = []
    try:
        for _ in range(3):
            trans += actor.round()[0]
        t0, s0, i0 = time.perf_counter(), actor.counters.env_steps, actor.counters.inference_s
        while time.perf_counter() - t0 < seconds:
            trans += actor.round()[0]
        dt = time.perf_counter() - t0
        return (actor.counters.env_steps - s0) / dt, (actor.counters.inference_s - i0) / dt, trans
    finally:
        actor.close()


def fill_replay(ds, transitions: list, n_points: int):
    from packbench.learned.actors import CloudProvider
    from packbench.learned.replay import Memory, ReplayBuffer

    memory = Memory(ReplayBuffer(max(len(transitions), 64), (32, 32), 500, n_points,
                                 points_provider=CloudProvider(ds, n_points), seed=0))
    for t in transitions:
        memory.add(t)
    return memory.replay


def learner_rate(ds, transitions: list, batch: int, points: int, seconds: float) -> tuple[float, float, float]:
    """(updates/s, updates/s with the margin term on 16 demonstrations, mean valid candidates)."""
    from packbench.learned.demos import same_placement
    from packbench.learned.networks import NetConfig
    from packbench.learned.rainbow import PLACEMENT, DemoLoss, Learner, RainbowConfig

    rb = fill_replay(ds, transitions, points)
    learner = Learner(NetConfig(), RainbowConfig(batch_size=batch), demo=DemoLoss(same=same_placement))

    def step(with_margin: bool) -> None:
        b = rb.sample(batch, learner.beta())
        demos = {PLACEMENT: rb.sample(16, 1.0)} if with_margin else {}
        result = learner.update({PLACEMENT: b}, demos)
        rb.update_priorities(b.indices, result.priorities[PLACEMENT])
        learner.sync_target()

    rates = []
    for with_margin, share in ((False, 1.0), (True, 0.5)):
        step(with_margin)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds * share:
            step(with_margin)
            n += 1
        rates.append(n / (time.perf_counter() - t0))
    valid = float(np.mean([t.mask.sum() for t in transitions]))
    return rates[0], rates[1], valid


def replay_bytes() -> tuple[int, int]:
    from packbench.learned.replay import ReplayBuffer

    keyed = ReplayBuffer(100_000, (32, 32), 500, 256, points_provider=lambda k: None).nbytes
    dense = ReplayBuffer(100_000, (32, 32), 500, 1024).nbytes
    return keyed, dense


def main() -> None:
    import torch

    from packbench.datasets.store import load_dataset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="blockout")
    ap.add_argument("--seconds", type=float, default=15.0, help="measuring time per row")
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--modes", default="partial,kinematic,full")
    ap.add_argument("--kinds", default="local,process")
    ap.add_argument("--learner-points", type=int, default=256)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = load_dataset(args.dataset)
    print(f"dataset {ds.name} ({len(ds.objects)} objects), {os.cpu_count()} CPUs, torch {torch.__version__}, 1 thread")
    print(f"\n{'actor':<28}{'env steps/s':>12}{'inference s/s':>15}")
    pool: list = []
    for mode in args.modes.split(","):
        for kind in args.kinds.split(","):
            rate, inf, trans = actor_rate(str(ds.root), mode, kind, args.envs, args.seconds)
            pool += trans
            print(f"{mode + ', ' + kind + f' x{args.envs}':<28}{rate:>12.1f}{inf:>15.2f}")
    print(f"\n{'learner (batch, points)':<28}{'updates/s':>12}{'ms/update':>11}{'+margin/s':>10}{'valid rows':>12}")
    for batch in (32, 16):
        for points in sorted({1024, args.learner_points}, reverse=True):
            ups, mps, valid = learner_rate(ds, pool, batch, points, args.seconds)
            print(f"{f'{batch}, {points}':<28}{ups:>12.2f}{1000 / ups:>11.0f}{mps:>10.2f}{valid:>12.0f}")
    keyed, dense = replay_bytes()
    print(f"\nreplay of 1e5 transitions: {keyed / 1e6:.1f} MB with the cloud provider (training), "
          f"{dense / 1e6:.1f} MB with float16 clouds stored")


if __name__ == "__main__":
    main()
