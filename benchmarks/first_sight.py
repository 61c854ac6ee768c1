"""What an object costs the first time a process meets it: its collision shape and its object maps.

An episode builds the PyBullet collision shape of each object it has not met before in its
process and loads the object's heightmaps for every rotation. For the first ``-n`` objects of a
dataset (their first pose), side by side in one process:

* the collision shape computed from the parts file (mass properties of each part's hull, the
  principal frame, the face planes of the exact rays, the body-frame OBJ text) against the same
  shape read back from ``<data root>/cache/shapes/`` (both then loaded by PyBullet);
* the maps file as written today (each field of every rotation in one array) against the
  earlier layout (six arrays per rotation), both read with ``np.load``;
* loading one shape's OBJ into PyBullet again and again, in a new world every 100 loads, as the
  episodes of a long evaluation do: from its file in the cache (named by its text's hash), and
  from a scratch file of a new name at every load, the way before. PyBullet keeps every file it
  has parsed, by name, for the rest of the process: the memory the process grows by is printed
  (its resident set, from ``/proc/self/statm``).

The shapes read back are checked bit for bit against the computed ones. A scratch cache folder
is used, so the data root is left as it was.

Usage::

    python benchmarks/first_sight.py --dataset general -n 200
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _old_layout(path: Path, maps: list) -> None:
    """The maps file layout before the packed one: six arrays per rotation (for the comparison)."""
    arrays = {}
    for k, m in enumerate(maps):
        arrays.update({f"bottom{k}": m.bottom, f"top{k}": m.top, f"offset{k}": m.offset,
                       f"transform{k}": m.transform, f"size{k}": m.size,
                       f"scalars{k}": np.array([m.height, m.theta], np.float64)})
    np.savez_compressed(path, n=np.array(len(maps)), **arrays)


def _read_old(path: Path) -> list:
    with np.load(path, allow_pickle=False) as z:
        return [(z[f"bottom{k}"], z[f"top{k}"], z[f"scalars{k}"], z[f"offset{k}"], z[f"transform{k}"], z[f"size{k}"])
                for k in range(int(z["n"]))]


def _resident_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _same(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("inertia", "rot", "points", "faces", "hull")) \
        and a.mass == b.mass and a.obj_text == b.obj_text \
        and all(np.array_equal(getattr(a.planes, f), getattr(b.planes, f)) for f in ("normals", "offsets", "corners"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="general")
    ap.add_argument("-n", type=int, default=200, help="objects (the dataset's first)")
    args = ap.parse_args()

    from packbench.config import EnvConfig
    from packbench.datasets.store import load_dataset
    from packbench.env._bullet import build_shape, import_pybullet, load_shape
    from packbench.env.core import PackingCore, _load_maps, _save_maps
    from packbench.env.factory import env_config_for

    ds = load_dataset(args.dataset)
    cfg: EnvConfig = env_config_for(ds)
    sim = cfg.sim
    core = PackingCore(ds, cfg)
    p = import_pybullet()
    cid = p.connect(p.DIRECT)
    objs = ds.objects[: args.n]
    t = {"computed": 0.0, "read": 0.0, "old maps": 0.0, "maps": 0.0}
    same, rotations = 0, 0
    with tempfile.TemporaryDirectory() as tmp:
        shapes = Path(tmp) / "shapes"
        # first, while the process's heap is fresh: PyBullet's kept parses grow it
        first = objs[0]
        text = build_shape(p, cid, ds.path(first.parts_file), first.volume, sim.density_kg_m3, sim.world_scale,
                           first.name, sim.merge_parts).obj_text
        loads, folder, grown = 2000, Path(tmp) / "obj", {}
        for how in ("warm-up", "cached file", "scratch files"):
            rss0 = _resident_mb()
            t0 = time.perf_counter()
            for k in range(loads):
                if k % 100 == 0:
                    p.resetSimulation(physicsClientId=cid)
                load_shape(p, cid, text, sim.world_scale, "x", None if how == "scratch files" else folder)
            grown[how] = ((time.perf_counter() - t0) / loads * 1e3, _resident_mb() - rss0)
        del grown["warm-up"]  # the worlds' own allocations settle in it
        p.resetSimulation(physicsClientId=cid)
        for k, obj in enumerate(objs):
            parts = ds.path(obj.parts_file)

            def build(cache):
                return build_shape(p, cid, parts, obj.volume, sim.density_kg_m3, sim.world_scale, obj.name,
                                   sim.merge_parts, planes=True, cache_dir=cache)

            t0 = time.perf_counter()
            computed = build(None)
            t1 = time.perf_counter()
            build(shapes)  # computes and writes the file
            t2 = time.perf_counter()
            read = build(shapes)
            t3 = time.perf_counter()
            t["computed"] += t1 - t0
            t["read"] += t3 - t2
            same += _same(computed, read)

            maps = core.maps.precompute(obj.name, 0, core.thetas)
            rotations += len(maps)
            old, new = Path(tmp) / f"old{k}.npz", Path(tmp) / f"new{k}.npz"
            _old_layout(old, maps)
            _save_maps(new, maps)
            t0 = time.perf_counter()
            _read_old(old)
            t1 = time.perf_counter()
            _load_maps(new, cfg.dh)
            t2 = time.perf_counter()
            t["old maps"] += t1 - t0
            t["maps"] += t2 - t1
    p.disconnect(cid)
    n = len(objs)
    print(f"{ds.name}, {n} objects (first pose, {rotations / n:.1f} rotations each); ms per object, wall")
    print(f"{'what':<36}{'earlier':>10}{'now':>10}{'ratio':>8}")
    print(f"{'collision shape (computed / read)':<36}{t['computed'] / n * 1e3:>10.2f}{t['read'] / n * 1e3:>10.2f}"
          f"{t['read'] / t['computed']:>8.2f}")
    print(f"{'object maps file (6 per rotation / 7)':<36}{t['old maps'] / n * 1e3:>10.2f}{t['maps'] / n * 1e3:>10.2f}"
          f"{t['maps'] / t['old maps']:>8.2f}")
    print(f"shapes read back bit for bit: {same} of {n}")
    print(f"{loads} loads of one shape's OBJ ({len(text) / 1e3:.1f} kB), a new world every 100: "
          + "; ".join(f"{how} {ms:.2f} ms per load, the process grew {mb:.1f} MB" for how, (ms, mb) in grown.items()))


if __name__ == "__main__":
    main()
