"""Unstable ends (a blow-up detected by the simulator) per dataset, old and new builds side by side.

The *new* build is a dataset as ``packbench prepare NAME`` makes it. The *old* build is the same
recipe with ``--set decompose.drop_detached_parts=false``: the source convex parts of the
disconnected bodies that the watertight stage drops stay in the object's collision shape, as in
builds made before that setting existed. The object's heightmaps come from its mesh, so such a
part is invisible to the candidates; a placement can release it inside a wall or a neighbour,
and the simulation blows up (``PackingSim.settle`` reports ``unstable``).

Both builds are prepared here (``<data root>/datasets/<id>`` and ``<id>-detached-parts``;
resumable, and a no-op when up to date). One method then plays the test sequences of ``--seed``
on each build in full physics, in this process, episode by episode as ``packbench eval`` plays
them (same episode seeds). Each build draws its own sequences; they differ only where an object's
list of poses changed.

Printed per dataset: the unstable rate of each build; mean utility and the paired difference
new - old (95% interval, 1.96 sd / sqrt(n)); how many episodes are identical (same placements,
termination and utility), overall and among those that did not end unstable on the old build;
which objects the unstable ends were placing; the objects whose collision parts differ.

Usage::

    python benchmarks/unstable.py                                   # blockout and general
    python benchmarks/unstable.py --dataset general -n 200 --method mtpe
"""

from __future__ import annotations

import argparse
import collections
import math
import sys
import time

import numpy as np

OLD_SUFFIX = "-detached-parts"


def build(recipe_name: str, old: bool):
    """Prepare (or reuse) one build of a recipe; return the loaded dataset."""
    from packbench.build.catalog import get_recipe
    from packbench.build.prepare import prepare_dataset
    from packbench.datasets.store import load_dataset
    from packbench.paths import datasets_root

    recipe = get_recipe(recipe_name)
    cfg = recipe.prepare_config({"decompose": {"drop_detached_parts": False}} if old else {})
    out = datasets_root() / (recipe.id + (OLD_SUFFIX if old else ""))
    shapes, sources = recipe.shapes([], None, cfg.seed)
    t0 = time.perf_counter()
    rep = prepare_dataset(shapes, out, cfg, name=recipe.name, sources=sources, env_hints=recipe.env_hints,
                          workers=1, progress=False, log=lambda msg: None)
    print(f"  {'old' if old else 'new'} build {out}: {rep.n_shapes} objects, {rep.n_reused} reused, "
          f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return load_dataset(out)


def play(ds, method_id: str, n: int, seed: int) -> list[dict]:
    """Play ``method_id`` on the first ``n`` test sequences of ``seed`` (full physics, buffer 1)."""
    from packbench.bench.runner import episode_seed, make_method, run_episode
    from packbench.datasets.sequences import generate_sequences
    from packbench.env.core import PackingCore
    from packbench.env.factory import env_config_for, make_generator

    core = PackingCore(ds, env_config_for(ds, {"sim": {"mode": "full"}}))
    method = make_method(method_id, core.dataset, core.cfg)
    gen, _ = make_generator(ds)
    out = []
    try:
        for seq in generate_sequences(gen, n, seed, "test"):
            res = run_episode(core, method, method_id, seq, episode_seed(seed, seq.sequence_id))
            k = res.n_packed
            out.append({"items": [(it.object, it.pose) for it in seq.items], "utility": res.utility,
                        "termination": res.termination, "placements": res.placements,
                        "placing": seq.items[k].object if k < len(seq.items) else None})
    finally:
        core.close()
    return out


def changed_objects(new, old) -> list[str]:
    """Objects whose collision parts file differs between the two builds."""
    names = []
    for obj in new.objects:
        if new.path(obj.parts_file).read_bytes() != old.path(old.object(obj.name).parts_file).read_bytes():
            names.append(obj.name)
    return names


def compare(name: str, old: list[dict], new: list[dict]) -> dict:
    n = len(old)
    u_old, u_new = np.array([e["utility"] for e in old]), np.array([e["utility"] for e in new])
    d = 100.0 * (u_new - u_old)
    same = np.array([a["placements"] == b["placements"] and a["termination"] == b["termination"]
                     and a["utility"] == b["utility"] for a, b in zip(old, new)])
    stable_before = np.array([a["termination"] != "unstable" for a in old])
    unstable = [sum(e["termination"] == "unstable" for e in runs) for runs in (old, new)]
    return {
        "dataset": name, "n": n, "same_sequences": sum(a["items"] == b["items"] for a, b in zip(old, new)),
        "unstable_old": unstable[0], "unstable_new": unstable[1],
        "utility_old": 100.0 * u_old.mean(), "utility_new": 100.0 * u_new.mean(),
        "diff": d.mean(), "ci": 1.96 * d.std(ddof=1) / math.sqrt(n) if n > 1 else float("nan"),
        "identical": int(same.sum()), "stable_before": int(stable_before.sum()),
        "identical_stable_before": int((same & stable_before).sum()),
        "placing_old": collections.Counter(e["placing"] for e in old if e["termination"] == "unstable"),
        "placing_new": collections.Counter(e["placing"] for e in new if e["termination"] == "unstable"),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", action="append", help="recipe name (repeatable; default: blockout, general)")
    ap.add_argument("-n", type=int, default=300, help="test sequences per dataset")
    ap.add_argument("--method", default="blbf", help="method id (a heuristic is cheapest)")
    ap.add_argument("--seed", type=int, default=0, help="test-sequence seed (packbench eval's --seed)")
    args = ap.parse_args(argv)
    if args.n < 2:
        ap.error(f"-n must be >= 2, got {args.n}")
    rows = []
    for name in args.dataset or ["blockout", "general"]:
        t0, c0 = time.perf_counter(), time.process_time()
        print(f"{name}:", file=sys.stderr)
        new_ds, old_ds = build(name, old=False), build(name, old=True)
        runs = {}
        for label, ds in (("old", old_ds), ("new", new_ds)):
            runs[label] = play(ds, args.method, args.n, args.seed)
        row = compare(name, runs["old"], runs["new"])
        row["changed"] = changed_objects(new_ds, old_ds)
        row["seconds"], row["cpu_seconds"] = time.perf_counter() - t0, time.process_time() - c0
        rows.append(row)
        print(f"  {2 * args.n} episodes in {row['seconds']:.0f} s wall, {row['cpu_seconds']:.0f} s CPU",
              file=sys.stderr)

    print(f"\n{args.method}, full physics, test sequences of seed {args.seed}; old = "
          f"decompose.drop_detached_parts=false\n")
    print("| dataset | n | unstable old | unstable new | utility old | utility new | new − old (95%) "
          "| identical episodes | identical, not unstable before |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        pct = lambda k: 100.0 * k / r["n"]  # noqa: E731
        print(f"| {r['dataset']} | {r['n']} | {r['unstable_old']} ({pct(r['unstable_old']):.1f}%) | "
              f"{r['unstable_new']} ({pct(r['unstable_new']):.1f}%) | {r['utility_old']:.2f}% | "
              f"{r['utility_new']:.2f}% | {r['diff']:+.2f} ± {r['ci']:.2f} | {r['identical']} / {r['n']} | "
              f"{r['identical_stable_before']} / {r['stable_before']} |")
    print()
    for r in rows:
        print(f"{r['dataset']}: {len(r['changed'])} object(s) with other collision parts "
              f"({', '.join(r['changed']) or 'none'}); {r['same_sequences']} / {r['n']} sequences identical")
        for label in ("old", "new"):
            objs = ", ".join(f"{o} x{k}" for o, k in r[f"placing_{label}"].most_common())
            print(f"  unstable ends ({label}) were placing: {objs or '-'}")


if __name__ == "__main__":
    main()
