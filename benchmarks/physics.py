"""Full-physics cost of a placement, the current defaults against the earlier physics, side by side.

Every test sequence is played twice in the same worker, once per physics, one right after the
other, so a shared machine's load drifts over both alike:

* ``legacy``: the physics before the speed-ups, as switches of today's code:
  ``merge_parts=False`` (every convex part of the decomposition is a hull of its own),
  ``cone_friction=True`` (Bullet's implicit friction cone) and ``rescan_tol_m=0`` (the heightmap
  is re-cast under every object whose pose changed at all, which in a settling pile is nearly
  always the whole bin), ``sleep=False`` (every object is simulated at every step of every
  settle) and ``rays="bullet"`` (PyBullet answers the heightmap's rays);
* ``current``: :class:`packbench.config.SimConfig`'s defaults.

``--set KEY=VALUE`` changes a field of the current physics (and of legacy, where ``LEGACY``
does not fix it). ``--baseline defaults`` plays the defaults instead of legacy as the other
side: a lever (``--set``) against the physics it would replace, its cost and its outcomes.

``--legacy-from FILE`` pairs with the legacy episodes of an earlier ``--records`` file instead
of playing them again (legacy is the same code path, bit for bit, whatever the current
defaults): only the current physics is played, and its times are printed without ratios, as
they were not measured side by side.

Per placement it times (CPU seconds of the worker process; PyBullet runs in it) the settle,
the heightmap update and the whole ``commit``; per episode the whole episode (decisions
included). It then pairs the two physics per sequence: the difference of mean utility with its
95% interval, identical episodes, and terminations per kind.

Usage::

    python benchmarks/physics.py --dataset blockout --method hm -n 500 --workers 2
    python benchmarks/physics.py --dataset general --method ours -n 500 --workers 2
    python benchmarks/physics.py --dataset blockout -n 20 --set rescan_tol_m=1e-5   # any SimConfig field
    python benchmarks/physics.py --dataset general --method ours -n 500 --set sleep=true
    python benchmarks/physics.py --dataset blockout -n 60 --baseline defaults --set solver_iterations=30
    python benchmarks/physics.py --dataset general -n 500 --records general-hm.jsonl  # resumable
    python benchmarks/physics.py --dataset general -n 30 --warm   # times without building shapes and maps
    python benchmarks/physics.py --dataset general -n 500 --set rays='"exact"' \
        --records general-hm-exact.jsonl --legacy-from general-hm.jsonl   # pair a variant only
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections import Counter

import numpy as np

LEGACY = {"merge_parts": False, "cone_friction": True, "rescan_tol_m": 0.0, "sleep": False, "rays": "bullet",
          "ray_radius_m": 0.0}


def _play(task):
    """Play sequences under both physics; return per-episode and per-placement records."""
    dataset, method_id, ids, seed, current, warm, names, base = task
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from packbench.bench.runner import make_method
    from packbench.datasets.sequences import generate_sequences
    from packbench.datasets.store import load_dataset
    from packbench.env.core import PackingCore
    from packbench.env.episode import episode_seed, run_episode
    from packbench.env.factory import env_config_for, make_generator

    ds = load_dataset(dataset)
    gen, _ = make_generator(ds)
    seqs = generate_sequences(gen, max(ids) + 1, seed, "test")
    cores, methods, clocks = {}, {}, {}
    for name, sim in ((base, {**current, **LEGACY} if base == "legacy" else {}), ("current", current)):
        if name not in names:
            continue
        cfg = env_config_for(ds, {"sim": {**sim, "mode": "full"}})
        cores[name] = core = PackingCore(ds, cfg)
        methods[name] = make_method(method_id, ds, cfg)
        clocks[name] = _instrument(core.sim)
    if warm:  # build every shape and map these sequences use, unmeasured
        for i in ids:
            for name in names:
                run_episode(cores[name], methods[name], method_id, seqs[i], episode_seed(seed, i))
    out = []
    for i in ids:
        for name in names:
            clock = clocks[name]
            for v in clock.values():
                v.clear()
            t0 = time.process_time()
            res = run_episode(cores[name], methods[name], method_id, seqs[i], episode_seed(seed, i))
            out.append({"physics": name, "sequence_id": i, "utility": res.utility, "n_packed": res.n_packed,
                        "termination": res.termination, "episode_cpu_s": time.process_time() - t0,
                        **{f"{k}_s" if k in ("settle", "rescan") else k: list(v) for k, v in clock.items()}})
    for core in cores.values():
        core.close()
    return out


def _instrument(sim) -> dict[str, list]:
    """Wrap ``sim.settle`` and ``sim.rescan`` to record CPU time per call (benchmark only).

    Code from before :meth:`~packbench.env.sim.PackingSim.rescan` existed (``benchmarks/versus.py``
    runs it) has only its settle timed.
    """
    clock: dict[str, list] = {"settle": [], "rescan": [], "steps": [], "bodies": []}
    settle, rescan = sim.settle, getattr(sim, "rescan", None)

    def timed_settle(*a, **k):
        t = time.process_time()
        res = settle(*a, **k)
        clock["settle"].append(time.process_time() - t)
        clock["steps"].append(res.steps)
        clock["bodies"].append(len(sim.bodies))
        return res

    def timed_rescan(*a, **k):
        t = time.process_time()
        res = rescan(*a, **k)
        clock["rescan"].append(time.process_time() - t)
        return res

    sim.settle = timed_settle
    if rescan is not None:
        sim.rescan = timed_rescan
    return clock


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="blockout")
    ap.add_argument("--method", default="hm")
    ap.add_argument("-n", type=int, default=20, help="test sequences (each played under both physics)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a SimConfig field of the current physics (JSON value)")
    ap.add_argument("--records", help="JSON-lines file of per-episode records: appended as sequences finish, "
                    "and sequences already in it are not played again (resume)")
    ap.add_argument("--legacy-from", metavar="FILE",
                    help="a --records file whose legacy episodes are paired with instead of played again")
    ap.add_argument("--baseline", choices=("legacy", "defaults"), default="legacy",
                    help="the other side: the earlier physics (default) or SimConfig's defaults")
    ap.add_argument("--chunk", type=int, default=10, help="sequences per task")
    ap.add_argument("--warm", action="store_true",
                    help="play each task's sequences once unmeasured first, so the times leave out building "
                    "collision shapes and object maps (once per shape in a long evaluation)")
    args = ap.parse_args()
    current = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    rows = []
    if args.records and os.path.exists(args.records):
        with open(args.records) as f:
            rows = [json.loads(line) for line in f if line.strip()]
    base = args.baseline
    names, legacy = (base, "current"), {}
    if args.legacy_from and base != "legacy":
        raise SystemExit("--legacy-from pairs with legacy episodes: it takes no --baseline defaults")
    if args.legacy_from:
        with open(args.legacy_from) as f:
            legacy = {r["sequence_id"]: r for r in map(json.loads, filter(str.strip, f)) if r["physics"] == "legacy"}
        missing = [i for i in range(args.n) if i not in legacy]
        if missing:
            raise SystemExit(f"{args.legacy_from}: no legacy episode for {len(missing)} of the {args.n} sequences "
                             f"(first: {missing[0]})")
        names = ("current",)
        done = {r["sequence_id"] for r in rows if r["physics"] == "current"}
    else:
        done = {r["sequence_id"] for r in rows if r["physics"] == "current"} & {r["sequence_id"] for r in rows
                                                                                 if r["physics"] == base}
    rows = [r for r in rows if r["sequence_id"] in done and r["physics"] in names]
    todo = [i for i in range(args.n) if i not in done]
    tasks = [(args.dataset, args.method, todo[k:k + args.chunk], args.seed, current, args.warm, names, base)
             for k in range(0, len(todo), args.chunk)]
    t0 = time.perf_counter()

    def keep(part: list[dict]) -> None:
        rows.extend(part)
        if args.records:  # only what was played here
            with open(args.records, "a") as f:
                f.writelines(json.dumps(r) + "\n" for r in part)

    if args.workers > 1:
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from multiprocessing import get_context

        with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
            for fut in as_completed([pool.submit(_play, t) for t in tasks]):
                keep(fut.result())
    else:
        for t in tasks:
            keep(_play(t))
    rows = [r for r in rows if r["sequence_id"] < args.n] + [legacy[i] for i in range(args.n) if legacy]
    report(rows, args, time.perf_counter() - t0, current)


def report(rows: list[dict], args, wall: float, current: dict) -> None:
    """Print the side-by-side table and the paired equality figures."""
    base = args.baseline
    by = {name: sorted((r for r in rows if r["physics"] == name), key=lambda r: r["sequence_id"])
          for name in (base, "current")}
    ms = lambda a, q: 1e3 * float(np.percentile(a, q)) if len(a) else math.nan  # noqa: E731
    n = len({r["sequence_id"] for r in rows})
    print(f"{args.dataset}, {args.method}, {n} test sequences (seed {args.seed}) per physics, "
          f"{args.workers} worker(s), {wall:.0f} s wall this run; CPU time per process"
          + (", shapes and maps built beforehand (--warm)" if args.warm else "") + "; current = SimConfig defaults"
          + (f" with {current}" if current else ""))
    print(f"{'physics':8s} {'settle med ms':>13s} {'p90':>7s} {'steps med':>9s} {'ms/step':>7s} {'rescan med ms':>13s} "
          f"{'episode med s':>13s} {'p90':>6s} {'utility':>8s} {'#objects':>8s}")
    med = {}
    for name, rs in by.items():
        settle = np.concatenate([r["settle_s"] for r in rs])
        rescan = np.concatenate([r["rescan_s"] for r in rs])
        steps = np.concatenate([r["steps"] for r in rs])
        ep = np.array([r["episode_cpu_s"] for r in rs])
        med[name] = (np.median(settle), np.median(ep), np.median(rescan))
        print(f"{name:8s} {ms(settle, 50):13.1f} {ms(settle, 90):7.1f} {np.median(steps):9.0f} "
              f"{1e3 * settle.sum() / max(1, steps.sum()):7.2f} {ms(rescan, 50):13.2f} {np.median(ep):13.2f} "
              f"{np.percentile(ep, 90):6.2f} {np.mean([r['utility'] for r in rs]):8.4f} "
              f"{np.mean([r['n_packed'] for r in rs]):8.2f}")
    if args.legacy_from:
        print(f"legacy episodes from {args.legacy_from}: the times were not measured side by side, so no ratios")
    else:
        print(f"current / {base}: settle median {med['current'][0] / med[base][0]:.2f}x, "
              f"rescan median {med['current'][2] / med[base][2]:.2f}x, episode median "
              f"{med['current'][1] / med[base][1]:.2f}x")
    d = np.array([c["utility"] - o["utility"] for c, o in zip(by["current"], by[base])])
    half = 1.96 * d.std(ddof=1) / math.sqrt(len(d)) if len(d) > 1 else math.nan
    same = int(np.sum(np.abs(d) < 1e-12))
    print(f"utility current - {base}: {100 * d.mean():+.2f} points, 95% CI ±{100 * half:.2f}; identical episodes "
          f"{same}/{len(d)}; better/equal/worse {int(np.sum(d > 1e-12))}/{same}/{int(np.sum(d < -1e-12))}")
    for name, rs in by.items():
        print(f"terminations {name:8s}", dict(sorted(Counter(r["termination"] for r in rs).items())))


if __name__ == "__main__":
    main()
