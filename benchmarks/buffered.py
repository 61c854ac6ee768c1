"""Decision time of the buffered policy ``ours`` (π_s + π) per object, at K = 3, 5, 10.

Usage::

    python benchmarks/buffered.py [--dataset blockout] [--buffers 3,5,10] [-n 3] [--repeats 200] [--learner]

Two tables, both with the default network sizes (randomly initialised: time does not depend on
the weights), ``torch.set_num_threads(1)``, on the CPU:

* **networks**: one π_s forward over K clouds of P = 1024 points plus one π forward over the
  picked object's N = 500 candidate rows of which 150 are valid (batch 1, inference mode);
* **episodes**: ``ours`` playing ``-n`` test sequences of the dataset (kinematic physics) with
  K = 1, 3, 5, 10: the time of ``select`` (π_s + π on the real observations) and of the whole
  decision (candidates and clouds of every buffered object, then ``select``), per object;
* **learner** (``--learner``): π_s's share of a joint training update — forward and backward
  of the ordering network at batch 32 over K clouds of ``learner_points`` (256) points each,
  whose keys are drawn from the dataset's (object, pose) keys — with a fresh subsample per
  row and slot (how the replay drew clouds before) and with one subsample per distinct key
  (the current replay, whose PointNet then encodes each distinct cloud once), side by side.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _network_times(buffers: list[int], repeats: int) -> None:
    import torch

    from packbench.learned.networks import CandidateQNet, NetConfig
    from packbench.learned.ordering import OrderNetConfig, OrderQNet

    pi, pi_s = CandidateQNet(NetConfig()).eval(), OrderQNet(OrderNetConfig()).eval()
    g = torch.Generator().manual_seed(0)
    hmap = torch.rand((1, 32, 32), generator=g) * 0.3
    cand = torch.rand((1, 500, 4), generator=g) * 0.3
    mask = torch.zeros((1, 500), dtype=torch.bool)
    mask[0, :150] = True
    print(f"networks: π_s over K clouds of 1024 points + π over N = 500 rows (150 valid), batch 1, 1 thread, "
          f"{repeats} repeats")
    print(f"{'K':>3s} {'π_s median ms':>14s} {'π median ms':>12s} {'π_s + π median ms':>18s} {'p90 ms':>7s}")
    for k in buffers:
        pts = torch.rand((1, k, 1024, 3), generator=g) * 0.1
        live = torch.ones((1, k), dtype=torch.bool)
        t_s, t_p, t_all = [], [], []
        with torch.inference_mode():
            for r in range(repeats + 10):
                t0 = time.perf_counter()
                slot = int(pi_s(hmap, pts, live)[1].argmax())
                t1 = time.perf_counter()
                pi(hmap, pts[:, slot], cand, mask)
                t2 = time.perf_counter()
                if r >= 10:
                    t_s.append(t1 - t0)
                    t_p.append(t2 - t1)
                    t_all.append(t2 - t0)
        print(f"{k:3d} {1e3 * np.median(t_s):14.2f} {1e3 * np.median(t_p):12.2f} {1e3 * np.median(t_all):18.2f} "
              f"{1e3 * np.percentile(t_all, 90):7.2f}")


def _episode_times(dataset: str, buffers: list[int], n: int) -> None:
    import torch

    from packbench.datasets.sequences import generate_sequences
    from packbench.datasets.store import load_dataset
    from packbench.env.core import PackingCore
    from packbench.env.episode import episode_seed
    from packbench.env.factory import env_config_for, make_generator
    from packbench.learned.checkpoint import save_checkpoint
    from packbench.learned.networks import CandidateQNet, NetConfig
    from packbench.learned.ordering import OrderNetConfig, OrderQNet, order_config, order_weights_path
    from packbench.learned.policy import LearnedPolicy, policy_config

    ds = load_dataset(dataset)
    seqs = generate_sequences(make_generator(ds)[0], n, 0, "test")
    stem = Path(tempfile.mkdtemp(prefix="pb-buffered-")) / "random"
    print(f"\nepisodes: ours on {n} {ds.name} test sequences, kinematic physics, random default-size weights, 1 thread")
    print(f"{'K':>3s} {'decisions':>9s} {'select median ms':>17s} {'select p90 ms':>14s} "
          f"{'decision median ms':>19s} {'decision mean ms':>17s}")
    for k in [1, *buffers]:
        env_cfg = env_config_for(ds, {"sim": {"mode": "kinematic"}, "buffer_size": k})
        net_cfg = NetConfig(container=env_cfg.container, dh=env_cfg.dh, n_points=env_cfg.n_points)
        save_checkpoint(stem, CandidateQNet(net_cfg), policy_config(env_cfg, net_cfg))
        order_cfg = OrderNetConfig(container=env_cfg.container, dh=env_cfg.dh, n_points=env_cfg.n_points,
                                   buffer_size=max(k, 10))
        save_checkpoint(order_weights_path(stem), OrderQNet(order_cfg), order_config(policy_config(env_cfg), order_cfg))
        policy = LearnedPolicy(stem, env_cfg)
        torch.set_num_threads(1)
        core = PackingCore(ds, env_cfg)
        selects, decisions = [], []
        for s in seqs:
            core.reset(s, seed=episode_seed(0, s.sequence_id))
            while not core.state.done:
                t0 = time.perf_counter()
                obs = core.observe(policy.action_set, with_points=True)
                if core.state.done:
                    break
                t1 = time.perf_counter()
                slot, row = policy.select(obs)
                t2 = time.perf_counter()
                selects.append(t2 - t1)
                decisions.append(t2 - t0)
                core.commit(slot, row, obs)
        core.close()
        print(f"{k:3d} {len(selects):9d} {1e3 * np.median(selects):17.2f} {1e3 * np.percentile(selects, 90):14.2f} "
              f"{1e3 * np.median(decisions):19.2f} {1e3 * np.mean(decisions):17.2f}")


def _learner_times(dataset: str, buffers: list[int], repeats: int, points: int = 256, batch: int = 32) -> None:
    import torch

    from packbench.datasets.store import load_dataset
    from packbench.learned.actors import CloudProvider
    from packbench.learned.ordering import OrderNetConfig, OrderQNet

    ds = load_dataset(dataset)
    keys = np.array([(i, p, 0) for i, o in enumerate(ds.objects) for p in range(len(o.poses))], np.int64)
    provider = CloudProvider(ds, points, seed=0)
    rng = np.random.default_rng(0)
    print(f"\nlearner: π_s forward + backward, batch {batch}, {points} points per cloud, keys drawn from "
          f"{len(keys)} {ds.name} (object, pose) keys, 1 thread, {repeats} repeats")
    print(f"{'K':>3s} {'distinct keys':>13s} {'per row ms':>11s} {'per key ms':>11s} {'speed-up':>9s}")
    for k in buffers:
        net = OrderQNet(OrderNetConfig(buffer_size=k))
        hmap = torch.rand((batch, 32, 32)) * 0.3
        live = torch.ones((batch, k), dtype=torch.bool)
        rows = keys[rng.integers(0, len(keys), batch * k)]
        per_row = torch.from_numpy(np.concatenate([provider(r[None]) for r in rows]).reshape(batch, k, points, 3))
        per_key = torch.from_numpy(provider(rows).reshape(batch, k, points, 3))
        times = {}
        for name, pts in (("row", per_row), ("key", per_key)):
            out = []
            for r in range(repeats + 2):
                t0 = time.perf_counter()
                net(hmap, pts, live)[1].sum().backward()
                if r >= 2:
                    out.append(time.perf_counter() - t0)
            times[name] = float(np.median(out))
        n_keys = len(np.unique(rows, axis=0))
        print(f"{k:3d} {n_keys:13d} {1e3 * times['row']:11.1f} {1e3 * times['key']:11.1f} "
              f"{times['row'] / times['key']:8.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="blockout")
    ap.add_argument("--buffers", default="3,5,10")
    ap.add_argument("-n", type=int, default=3, help="test sequences per K in the episode table (0: skip it)")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--learner", action="store_true", help="also the learner table (--dataset's keys)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    buffers = [int(k) for k in args.buffers.split(",")]
    _network_times(buffers, args.repeats)
    if args.n > 0:
        _episode_times(args.dataset, buffers, args.n)
    if args.learner:
        _learner_times(args.dataset, buffers, max(3, args.repeats // 20))


if __name__ == "__main__":
    main()
