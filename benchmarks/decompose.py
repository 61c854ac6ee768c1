"""CoACD presets on procedural concave meshes: seconds, hull count and volume ratio.

Usage::

    python benchmarks/decompose.py                 # every preset on every mesh
    python benchmarks/decompose.py --presets fast  # one preset

Meshes (metres): an L-profile angle bar, a thin-walled bowl (a sphere minus a smaller sphere
minus the top cap, with manifold3d) and a torus. Each row is one uncached run of
:func:`packbench.build.decompose.decompose`; the last column is a cache hit of the same call.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _arrays(solid) -> tuple[np.ndarray, np.ndarray]:
    mesh = solid.to_mesh()
    return np.asarray(mesh.vert_properties, np.float64)[:, :3], np.asarray(mesh.tri_verts, np.int64)


def meshes() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The benchmark meshes: name -> (vertices (n, 3) metres, faces (m, 3))."""
    import manifold3d as m3d
    import trimesh

    profile = m3d.Manifold.cube([0.10, 0.01, 0.15]) + m3d.Manifold.cube([0.01, 0.10, 0.15])
    cap = m3d.Manifold.cube([0.3, 0.3, 0.3], True).translate([0.0, 0.0, 0.17])
    bowl = m3d.Manifold.sphere(0.08, 48) - m3d.Manifold.sphere(0.072, 48) - cap
    torus = trimesh.creation.torus(0.06, 0.02, major_sections=32, minor_sections=16)
    return {
        "L-profile": _arrays(profile),
        "bowl": _arrays(bowl),
        "torus": (np.asarray(torus.vertices), np.asarray(torus.faces, np.int64)),
    }


def main() -> None:
    from packbench.build.decompose import PRESETS, decompose
    from packbench.config import DecomposeConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    args = parser.parse_args()
    print(f"{'mesh':<10} {'faces':>6} {'preset':<8} {'seconds':>8} {'hulls':>6} {'vol ratio':>10} {'max verts':>10}"
          f" {'cache ms':>9}")
    for name, (v, f) in meshes().items():
        for preset in args.presets:
            cfg = DecomposeConfig(preset=preset)
            with tempfile.TemporaryDirectory() as tmp:
                res = decompose(v, f, cfg, cache_dir=Path(tmp), name=name)
                t0 = time.perf_counter()
                hit = decompose(v, f, cfg, cache_dir=Path(tmp), name=name)
                hit_ms = (time.perf_counter() - t0) * 1e3
            assert hit.method == "cache", hit.method
            max_verts = max(len(pv) for pv, _ in res.parts)
            print(f"{name:<10} {len(f):>6} {preset:<8} {res.seconds:>8.2f} {res.n_hulls:>6} "
                  f"{res.hull_volume_ratio:>10.3f} {max_verts:>10} {hit_ms:>9.1f}", flush=True)


if __name__ == "__main__":
    main()
