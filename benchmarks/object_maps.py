"""Object heightmaps from the mesh and from the collision parts, side by side, per dataset.

    python benchmarks/object_maps.py --dataset blockout --dataset kitchen --dataset abc
    python benchmarks/object_maps.py --dataset kitchen --category bowl

For every object and kept pose of a prepared dataset (optionally one category), the bottom and
top maps at θ = 0 are rasterised twice, from the watertight mesh (``env.object_maps=mesh``) and
from the convex collision parts the simulator uses (``parts``, the default), and compared over
the cells either covers. Per dataset it prints how many poses give identical maps (coverage
equal and every height within 1 µm), the median and largest height difference, and two
volumes computed exactly with manifold3d: the parts' union over the mesh's volume (median, and
how many objects exceed 1.3 times), and the
share of the mesh's cavity (its convex hull less the mesh) that the parts fill,
``vol(union \\ mesh) / vol(hull \\ mesh)`` (objects whose cavity is under 1% of their hull are
left out of that median). Where the parts fill a cavity, a packer reading the parts' maps sees
no room in it, and a simulated object cannot enter it either.
"""

from __future__ import annotations

import argparse

import numpy as np


def volumes(mesh, parts) -> tuple[float, float]:
    """``(vol(union) / vol(mesh), cavity share filled)`` for one object; NaN share without a cavity."""
    import manifold3d as m3d

    from packbench.build.fusion import to_manifold
    from packbench.datasets.hulls import hull_mesh

    v, f = mesh
    body = to_manifold(v, f)
    union = m3d.Manifold.batch_boolean([to_manifold(pv, pf) for pv, pf in parts], m3d.OpType.Add)
    hull = to_manifold(*hull_mesh(np.asarray(v, np.float64)))
    vol_mesh, vol_union, vol_hull = body.volume(), union.volume(), hull.volume()
    outside = (union - body).volume()
    cavity = vol_hull - vol_mesh
    share = outside / cavity if cavity > 0.01 * vol_hull else float("nan")
    return vol_union / vol_mesh, share


def compare(dataset, category: str | None) -> dict:
    """Map and volume figures of one dataset (see the module docstring)."""
    from packbench.datasets.hulls import concat_parts
    from packbench.env.factory import env_config_for
    from packbench.env.heightmap import object_maps

    dh = env_config_for(dataset, {}).dh  # the cell the dataset's recipe evaluates with
    same, differs, diffs, ratios, shares, n_obj = 0, 0, [], [], [], 0
    for obj in dataset.objects:
        if category is not None and obj.category != category:
            continue
        n_obj += 1
        mesh = dataset.load_mesh(obj.name)
        parts = dataset.load_parts(obj.name)
        soup = concat_parts(parts)
        for pose in obj.poses:
            a = object_maps(*mesh, pose.transform, 0.0, dh)
            b = object_maps(*soup, pose.transform, 0.0, dh)
            if a.shape != b.shape or not np.array_equal(a.covered, b.covered):
                differs += 1
                continue
            c = a.covered
            d = max(float(np.abs(a.bottom[c] - b.bottom[c]).max(initial=0.0)),
                    float(np.abs(a.top[c] - b.top[c]).max(initial=0.0)))
            diffs.append(d)
            same += d <= 1e-6
        r, s = volumes(mesh, parts)
        ratios.append(r)
        shares.append(s)
    shares = [s for s in shares if np.isfinite(s)]
    return {"dataset": dataset.name + (f" ({category})" if category else ""), "objects": n_obj,
            "dh": dh, "poses": len(diffs) + differs, "identical": same, "coverage_differs": differs,
            "median_mm": 1e3 * float(np.median(diffs)) if diffs else float("nan"),
            "max_mm": 1e3 * float(np.max(diffs)) if diffs else float("nan"),
            "union_ratio": float(np.median(ratios)) if ratios else float("nan"),
            "union_over_1_3": int(sum(r > 1.3 for r in ratios)),
            "cavity_objects": len(shares),
            "cavity_filled": float(np.median(shares)) if shares else float("nan")}


def main(argv=None) -> None:
    from packbench.datasets.store import load_dataset

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", action="append", help="prepared dataset name or folder (repeatable)")
    ap.add_argument("--category", default=None, help="only objects of this category")
    args = ap.parse_args(argv)
    rows = [compare(load_dataset(name), args.category) for name in (args.dataset or ["blockout"])]
    print("\nObject maps at θ = 0: the mesh's vs the collision parts'\n")
    print("| dataset | objects | Δh | poses | identical | coverage differs | median max-diff | largest diff "
          "| union / mesh volume (median) | union > 1.3 × mesh | objects with a cavity "
          "| cavity filled by the parts (median) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['dataset']} | {r['objects']} | {100 * r['dh']:.1f} cm | {r['poses']} | {r['identical']} | "
              f"{r['coverage_differs']} | {r['median_mm']:.2f} mm | {r['max_mm']:.1f} mm | {r['union_ratio']:.2f} "
              f"| {r['union_over_1_3']} | {r['cavity_objects']} | {100 * r['cavity_filled']:.0f}% |")

if __name__ == "__main__":
    main()
