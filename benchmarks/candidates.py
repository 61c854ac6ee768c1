"""Benchmark candidate generation (docs/method/candidates.md) on random half-full box scenes.

Each scene is timed ``--repeats`` times after a warm-up and its minimum kept, so that other
processes preempting this one on a shared machine do not masquerade as slow scenes. Prints
median / p90 (over scenes) milliseconds of the landing-height stage, the regions + contours stage,
and the total (including the cached object-map lookup), plus the mean / max number of
candidates before truncation to N, over ``--scenes`` random scenes. Objects are random boxes,
cylinders, capsules, cones and ellipsoids of 3-15 cm extents in 8 rotations (Δθ = π/4) on the
default 0.32 x 0.32 x 0.30 m bin at Δh = 1 cm, Δg = 2, Δz = 1 cm, N = 500.

Run single-threaded for the one-core figure::

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/candidates.py --scenes 200
"""

from __future__ import annotations

import argparse
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402


def box_scene(rng: np.random.Generator, nx: int, ny: int, sz: float, fill: float = 0.5, tries: int = 8) -> np.ndarray:
    """A heightmap of stacked boxes, filled until the mean height reaches ``fill * sz``.

    Each box (2-10 cells square-ish footprint, 2-10 cm tall) goes to the lowest-landing of
    ``tries`` random positions, like a greedy packer would put it: scenes stay layered and
    mostly feasible rather than becoming random towers.

    Args:
        rng: random generator.
        nx, ny: grid cells.
        sz: container height, metres.
        fill: target mean height as a fraction of ``sz``.
        tries: random positions tried per box.

    Returns:
        (nx, ny) float32 heights, metres.
    """
    H = np.zeros((nx, ny), dtype=np.float32)
    for _ in range(10_000):
        if H.mean() >= fill * sz:
            break
        w, l = rng.integers(2, 11, size=2)
        xs, ys = rng.integers(0, nx - w + 1, size=tries), rng.integers(0, ny - l + 1, size=tries)
        z = [H[x : x + w, y : y + l].max() for x, y in zip(xs, ys)]
        k = int(np.argmin(z))
        top = z[k] + rng.uniform(0.02, 0.10)
        if top <= sz:
            H[xs[k] : xs[k] + w, ys[k] : ys[k] + l] = top
    return H


def random_objects(rng: np.random.Generator, n: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``n`` random primitive meshes (name, vertices, faces), extents 3-15 cm, on z = 0."""
    import trimesh

    kinds = ["box", "cylinder", "capsule", "cone", "ellipsoid"]
    out = []
    for k in range(n):
        kind = kinds[k % len(kinds)]
        ext = rng.uniform(0.03, 0.15, size=3)
        if kind == "box":
            m = trimesh.creation.box(extents=ext)
        elif kind == "cylinder":
            m = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=32)
        elif kind == "capsule":
            m = trimesh.creation.capsule(radius=0.5, height=1.0, count=[16, 16])
        elif kind == "cone":
            m = trimesh.creation.cone(radius=0.5, height=1.0, sections=32)
        else:
            m = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
        m.apply_scale(ext / m.extents)
        m.apply_translation(-m.bounds[0])
        out.append((f"{kind}_{k}", m.vertices.copy(), m.faces.copy()))
    return out


def _stats(x: list[float]) -> tuple[float, float]:
    a = np.asarray(x) * 1e3
    return float(np.median(a)), float(np.percentile(a, 90))


def time_generation(cache, names, picks, scenes, thetas, cfg, repeats: int) -> dict[str, list]:
    """Per scene: min over ``repeats`` of (total, landing, regions) seconds, and counts."""
    from packbench.config import EnvConfig
    from packbench.env.candidates import generate_candidates

    uncapped = EnvConfig(n_candidates=100_000)
    out: dict[str, list] = {"total": [], "landing": [], "regions": [], "count": [], "kept": []}
    for H, p in zip(scenes, picks):
        best = None
        for _ in range(repeats + 1):  # one warm-up pass, then the per-scene minimum
            tm: dict = {}
            t0 = time.perf_counter()
            maps = cache.get_all(names[p], 0, thetas)
            cands = generate_candidates(H, maps, thetas, cfg, timings=tm)
            run = (time.perf_counter() - t0, tm["landing_s"], tm["regions_s"])
            best = run if best is None or run[0] < best[0] else best
        for key, v in zip(("total", "landing", "regions"), best):
            out[key].append(v)
        out["count"].append(generate_candidates(H, maps, thetas, uncapped).n_valid)
        out["kept"].append(cands.n_valid)
    return out


def lz_grey_dilation(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Landing heights by scipy's non-flat grey dilation (the alternative to the gather)."""
    from scipy import ndimage

    fp = np.isfinite(b)
    full = ndimage.grey_dilation(H, footprint=fp[::-1, ::-1], structure=np.where(fp, -b, 0)[::-1, ::-1], mode="nearest")
    (nx, ny), (w, l) = H.shape, b.shape
    ox, oy = (w - 1) // 2, (l - 1) // 2  # origin of the flipped structure (checked against gather)
    return np.maximum(full[ox : ox + nx - w + 1, oy : oy + ny - l + 1], 0)


def compare_lz_methods(cache, names, picks, scenes, thetas, repeats: int) -> dict[str, list]:
    """Stride-1 landing heights of all rotations: the gather used vs grey dilation (checked equal)."""
    from packbench.env.candidates import landing_heights

    alt: dict[str, list] = {"gather": [], "grey_dilation": []}
    for H, p in zip(scenes, picks):
        maps = cache.get_all(names[p], 0, thetas)
        for key, fn in (("gather", landing_heights), ("grey_dilation", lz_grey_dilation)):
            dt = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                res = [fn(H, m.bottom) for m in maps]
                dt.append(time.perf_counter() - t0)
            alt[key].append(min(dt))
        ref = [landing_heights(H, m.bottom) for m in maps]
        assert all(np.allclose(a, b) for a, b in zip(res, ref)), "grey_dilation disagrees with the gather"
    return alt


def main() -> None:
    from packbench.config import EnvConfig
    from packbench.env.heightmap import ObjectMapCache, rotation_grid

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--objects", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per scene; the minimum is kept (shared CPUs)")
    args = ap.parse_args()

    cfg = EnvConfig()
    rng = np.random.default_rng(args.seed)
    objs = {name: (v, f) for name, v, f in random_objects(rng, args.objects)}
    cache = ObjectMapCache(lambda name, pose: (*objs[name], np.eye(4)), cfg.dh)
    thetas = rotation_grid(cfg.dtheta)
    t = time.perf_counter()
    for name in objs:
        cache.precompute(name, 0, thetas)
    t_maps = (time.perf_counter() - t) / (len(objs) * len(thetas))
    nx, ny = cfg.container.grid_shape(cfg.dh)
    scenes = [box_scene(rng, nx, ny, cfg.container.sz) for _ in range(args.scenes)]
    names = list(objs)
    picks = rng.integers(0, len(names), size=args.scenes)
    res = time_generation(cache, names, picks, scenes, thetas, cfg, args.repeats)
    alt = compare_lz_methods(cache, names, picks[:50], scenes[:50], thetas, args.repeats)

    print(f"candidate generation (per-scene min of {args.repeats}), {args.scenes} half-full box scenes,"
          f" {len(objs)} objects x {len(thetas)} rotations, {nx}x{ny} map, dg={cfg.dg}, N={cfg.n_candidates}")
    print(f"object maps (cache miss, once per pose and rotation): {t_maps * 1e3:.1f} ms mean")
    print("| stage | median ms | p90 ms |\n|---|---|---|")
    rows = [("landing heights (dg grid)", res["landing"]), ("regions + contours + top-N", res["regions"]),
            ("total incl. cached map lookup", res["total"])]
    rows += [(f"lz stride 1, {len(thetas)} rotations, {key}", xs) for key, xs in alt.items()]
    for label, xs in rows:
        med, p90 = _stats(xs)
        print(f"| {label} | {med:.3f} | {p90:.3f} |")
    print(f"candidates before truncation: mean {np.mean(res['count']):.1f}, max {np.max(res['count'])};"
          f" kept (<= N): mean {np.mean(res['kept']):.1f}")
    print(f"target: total median <= 3 ms -> {'met' if np.median(res['total']) <= 3e-3 else 'MISSED'}")


if __name__ == "__main__":
    main()
