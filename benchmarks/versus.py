"""Full-physics episodes of this checkout against an earlier commit's code, side by side.

``benchmarks/physics.py`` compares physics settings within today's code. This script compares
code: it extracts ``--ref`` (``git archive``) into a scratch folder and plays the same test
sequences, with the same method, under each code's own default full physics, in two worker
processes that take turns: a chunk of sequences in one, then the same chunk in the other, one
process running at a time, so a shared machine's drift falls on both alike and neither runs
beside the other. Each process imports packbench from its own tree (``PYTHONPATH``) and
checks that it did.

Per placement it times the settle (CPU seconds of ``PackingSim.settle``), per episode the whole
episode (decisions, candidates and heightmap included), and it prints both codes' medians and
90th percentiles, their ratios, and mean utilities. With ``--warm`` each sequence is first
played once unmeasured, so building collision shapes and object maps (once per shape in a long
evaluation) is left out.

The default ``--ref``, ``2118dcc``, is the code as it stood before the physics speed-ups (the
friction cone, every body simulated at every step, PyBullet's rays, full rescans, scipy
rotations per pose query). Any commit whose ``make_method`` takes either today's arguments or
that commit's, and which reads today's prepared datasets, can be given.

Usage::

    python benchmarks/versus.py --dataset general --method hm -n 30 --warm
    python benchmarks/versus.py --dataset blockout --method hm -n 60
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_REF = "2118dcc"
_MARK = "versus> "  # prefix of a worker's answers on its stdout


def _child(args) -> None:
    """Serve chunks with the packbench on PYTHONPATH: read JSON lists of sequence ids, write JSON lists of records."""
    import packbench

    want = Path(args.expect_root).resolve()
    got = Path(packbench.__file__).resolve().parent.parent
    if got != want:
        raise SystemExit(f"versus.py: imported packbench from {got}, expected {want}")
    from physics import _instrument  # benchmarks/physics.py, beside this script

    from packbench.bench.runner import make_method
    from packbench.datasets.sequences import generate_sequences
    from packbench.datasets.store import load_dataset
    from packbench.env.core import PackingCore
    from packbench.env.episode import episode_seed, run_episode
    from packbench.env.factory import env_config_for, make_generator

    ds = load_dataset(args.dataset)
    gen, _ = make_generator(ds)
    seqs = generate_sequences(gen, args.n, args.seed, "test")
    cfg = env_config_for(ds, {"sim": {"mode": "full"}})
    core = PackingCore(ds, cfg)
    if list(inspect.signature(make_method).parameters)[1] == "dataset":
        method = make_method(args.method, ds, cfg)
    else:  # the signature of December 2026's early code: (method_id, order, checkpoint, env_cfg, dataset name)
        method = make_method(args.method, None, None, cfg, ds.name)
    clock = _instrument(core.sim)
    print(_MARK + "ready", flush=True)
    for line in sys.stdin:
        out = []
        for i in json.loads(line):
            if args.warm:
                run_episode(core, method, args.method, seqs[i], episode_seed(args.seed, i))
            for v in clock.values():
                v.clear()
            t0 = time.process_time()
            res = run_episode(core, method, args.method, seqs[i], episode_seed(args.seed, i))
            out.append({"sequence_id": i, "episode_cpu_s": time.process_time() - t0, "settle_s": list(clock["settle"]),
                        "steps": list(clock["steps"]), "utility": res.utility, "n_packed": res.n_packed,
                        "termination": res.termination})
        print(_MARK + json.dumps(out), flush=True)
    core.close()


def _extract(ref: str, into: Path) -> str:
    """Write commit ``ref``'s tree into ``into``; its full hash."""
    full = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", f"{ref}^{{commit}}"],
                          check=True, capture_output=True, text=True).stdout.strip()
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", full], check=True,
                         capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=tar, check=True)
    return full


def _answer(name: str, proc: subprocess.Popen, errors) -> str:
    """The next answer a worker writes (other output skipped), or its error."""
    for line in proc.stdout:
        if line.startswith(_MARK):
            return line[len(_MARK):]
    errors.seek(0)
    raise SystemExit(f"versus.py: the {name} code failed:\n{errors.read()[-3000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", default=DEFAULT_REF, help="the earlier commit (default: %(default)s)")
    ap.add_argument("--dataset", default="blockout")
    ap.add_argument("--method", default="hm")
    ap.add_argument("-n", type=int, default=30, help="test sequences")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--warm", action="store_true", help="play each sequence once unmeasured first")
    ap.add_argument("--chunk", type=int, default=5, help="sequences per turn")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--expect-root", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return _child(args)
    with tempfile.TemporaryDirectory(prefix="packbench_versus_") as tmp:
        ref_root = Path(tmp) / "ref"
        ref_root.mkdir()
        full = _extract(args.ref, ref_root)
        common = [sys.executable, str(Path(__file__).resolve()), "--child", "--dataset", args.dataset,
                  "--method", args.method, "-n", str(args.n), "--seed", str(args.seed)]
        common += ["--warm"] if args.warm else []
        procs, errors = {}, {}
        for name, root in (("ref", ref_root), ("this", ROOT)):
            env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
            errors[name] = open(Path(tmp) / f"{name}.err", "w+")
            procs[name] = subprocess.Popen(common + ["--expect-root", str(root)], env=env, cwd=tmp, text=True,
                                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=errors[name])
        try:
            for name, proc in procs.items():
                _answer(name, proc, errors[name])  # "ready": loaded, before the clock starts
            runs: dict[str, list[dict]] = {name: [] for name in procs}
            t0 = time.perf_counter()
            for k in range(0, args.n, args.chunk):
                ids = list(range(k, min(args.n, k + args.chunk)))
                for name, proc in procs.items():  # one at a time
                    proc.stdin.write(json.dumps(ids) + "\n")
                    proc.stdin.flush()
                    runs[name] += json.loads(_answer(name, proc, errors[name]))
            wall = time.perf_counter() - t0
        finally:
            for proc in procs.values():
                if proc.stdin:
                    proc.stdin.close()
                proc.wait(timeout=60)
            for f in errors.values():
                f.close()
    report(runs, args, full, wall)


def report(runs: dict[str, list[dict]], args, ref_hash: str, wall: float) -> None:
    """The side-by-side table."""
    print(f"{args.dataset}, {args.method}, {args.n} test sequences (seed {args.seed}), full physics, each code's "
          f"defaults; ref = {ref_hash[:10]}, this = the checkout; {wall:.0f} s wall, the two codes taking "
          f"turns of {args.chunk} sequences" + ("; shapes and maps built beforehand (--warm)" if args.warm else ""))
    print(f"{'code':5s} {'settle med ms':>13s} {'p90':>7s} {'steps med':>9s} {'episode med s':>13s} {'p90':>6s} "
          f"{'mean':>6s} {'utility':>8s} {'#objects':>8s}")
    stats = {}
    for name in ("ref", "this"):
        rs = runs[name]
        settle = np.concatenate([r["settle_s"] for r in rs])
        ep = np.array([r["episode_cpu_s"] for r in rs])
        stats[name] = (np.median(settle), np.median(ep), ep.mean())
        print(f"{name:5s} {1e3 * np.median(settle):13.1f} {1e3 * np.percentile(settle, 90):7.1f} "
              f"{np.median(np.concatenate([r['steps'] for r in rs])):9.0f} {np.median(ep):13.3f} "
              f"{np.percentile(ep, 90):6.3f} {ep.mean():6.3f} {np.mean([r['utility'] for r in rs]):8.4f} "
              f"{np.mean([r['n_packed'] for r in rs]):8.2f}")
    a, b = stats["this"], stats["ref"]
    print(f"this / ref: settle median {a[0] / b[0]:.2f}x, episode median {a[1] / b[1]:.2f}x, "
          f"episode mean {a[2] / b[2]:.2f}x")


if __name__ == "__main__":
    main()
