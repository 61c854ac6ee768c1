"""Watertight reconstruction: route, CPU seconds and fidelity on closed-form and real inputs.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/watertight.py            # everything (about a minute)
    python benchmarks/watertight.py --quick                      # skip the 1M-face inputs
    python benchmarks/watertight.py --urdfs 100                  # more random_urdfs objects

Rows: a closed box (pass), the box without its top (tsdf and voxel), a bowl forced through TSDF,
two overlapping boxes (union), a triangle soup (rejected), a 999,000-face open sphere scan with
radial noise (tsdf), a 1.3M-face closed icosphere (pass, simplified), and the first
``--urdfs`` pybullet random_urdfs objects (union of their VHACD parts; summary row). Columns:
route, input / output faces, relative volume error against the closed form (or drift against
the input where the input's volume means something), mean surface distance relative to the
largest extent, CPU seconds of :func:`make_watertight` (single thread; ``time.process_time``,
so other processes on a shared machine do not inflate it). Each is timed after a warm-up.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "datasets"))
from packbench.build.watertight import WatertightError, make_watertight  # noqa: E402
from packbench.config import WatertightConfig  # noqa: E402
from packbench.types import Shape  # noqa: E402

from fixtures_broken import BOX, bowl_arrays, box, open_box, open_sphere_scan, soup  # noqa: E402


def _cases(quick: bool):
    """(label, shape, config, exact volume or None)."""
    import trimesh

    b, ob = box(), open_box()
    bv, bf = bowl_arrays()
    two = trimesh.util.concatenate([box(), box(at=(0.05, 0.03, 0.02))])
    union = 2 * np.prod(BOX) - (BOX[0] - 0.05) * (BOX[1] - 0.03) * (BOX[2] - 0.02)
    yield "closed box", Shape("box", b.vertices, b.faces), WatertightConfig(), float(np.prod(BOX))
    yield "open box", Shape("open", ob.vertices, ob.faces), WatertightConfig(), float(np.prod(BOX))
    yield ("open box (voxel)", Shape("open", ob.vertices, ob.faces), WatertightConfig(backend="voxel"),
           float(np.prod(BOX)))
    yield "bowl (tsdf)", Shape("bowl", bv, bf), WatertightConfig(backend="tsdf"), float(trimesh.Trimesh(bv, bf).volume)
    yield "two overlapping boxes", Shape("two", two.vertices, two.faces), WatertightConfig(), float(union)
    yield "triangle soup", Shape("soup", *soup()), WatertightConfig(), None
    if not quick:
        sv, sf = open_sphere_scan()
        cut = 0.05 * (1 - np.sin(1.2))
        vol = 4 / 3 * np.pi * 0.05**3 - np.pi * cut**2 * (3 * 0.05 - cut) / 3
        yield "1M-face open scan", Shape("scan", sv, sf), WatertightConfig(), float(vol)
        ico = trimesh.creation.icosphere(subdivisions=8, radius=0.05)
        yield "1.3M-face closed sphere", Shape("ico", ico.vertices, ico.faces), WatertightConfig(), float(ico.volume)


def _row(label: str, shape: Shape, cfg: WatertightConfig, exact: float | None) -> str:
    cpu = time.process_time()
    try:
        r = make_watertight(shape, cfg)
    except WatertightError as exc:
        cpu = time.process_time() - cpu
        return f"| {label} | rejected | {len(shape.faces)} | - | - | - | {cpu:.2f} | {str(exc)[:60]} |"
    cpu = time.process_time() - cpu
    q = r.qa
    err = (q["volume_after"] / exact - 1) if exact else q.get("volume_drift", float("nan"))
    return (f"| {label} | {r.method} | {len(shape.faces)} | {len(r.faces)} | {err:+.2%} | "
            f"{q['surface_dist_mean_rel']:.2%} | {cpu:.2f} | |")


def _urdf_summary(n: int) -> str:
    from packbench.build.sources import RandomUrdfsSource, Rejected

    shapes = [s for s in RandomUrdfsSource(limit=n) if not isinstance(s, Rejected)]
    secs, methods, rejected = [], [], 0
    for s in shapes:
        cpu = time.process_time()
        try:
            methods.append(make_watertight(s).method)
        except WatertightError:
            rejected += 1
        secs.append(time.process_time() - cpu)
    kinds = ", ".join(f"{m} {methods.count(m)}" for m in sorted(set(methods)))
    return (f"| random_urdfs first {n} | {kinds}; rejected {rejected} | - | - | - | - | "
            f"{np.mean(secs):.3f} mean, {np.max(secs):.3f} max | |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip the 1M-face inputs")
    ap.add_argument("--urdfs", type=int, default=30, help="random_urdfs objects to run (0: none)")
    args = ap.parse_args()
    warm = open_box()
    make_watertight(Shape("warm", warm.vertices, warm.faces))  # imports, embree and skimage warm-up
    print("| input | route | faces in | faces out | volume error | mean dist / extent | CPU s | note |")
    print("|---|---|---|---|---|---|---|---|")
    for case in _cases(args.quick):
        print(_row(*case), flush=True)
    if args.urdfs:
        print(_urdf_summary(args.urdfs))


if __name__ == "__main__":
    main()
