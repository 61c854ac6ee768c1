"""Procedural mechanical parts built with manifold3d CSG (the ``abc`` recipe's offline default).

Each *family* is a pair ``sample(rng) -> params`` / ``build(params) -> Manifold``. Parameters are
metres (rounded to 0.1 mm, see :func:`packbench.build.procedural.q`) or counts, so the
provenance record rebuilds the exact part with :func:`build_part`. Sizes are chosen so that the
largest extent lies in 3-15 cm (a 0.32 m bin then holds tens of parts); circles use 12-48
segments depending on radius, keeping a part at a few thousand triangles.

Families: L/T/U/C/I profiles, angle brackets with holes (optional gusset), flanges with a
bolt circle and hub, spur gears with a bore (trapezoid-flank teeth, optional keyway, hub and
lightening holes), pipe elbows/tees/crosses/reducers (hollow, open ended), hex nuts, washers,
stepped shafts with a keyway, V-groove pulleys, slotted plates and hinge leaves.
"""

from __future__ import annotations

import math
from typing import Callable

import manifold3d as m3d
import numpy as np

from packbench import _libm as libm
from packbench.build.procedural import as_generator, draw_seeds, q, shape_from_manifold
from packbench.types import Shape

__all__ = ["FAMILIES", "mechanical_parts", "build_part", "sample_part"]

CS, M = m3d.CrossSection, m3d.Manifold
EPS = 1e-3  # cutters overshoot the faces they cut by 1 mm so no coplanar faces remain


# --------------------------------------------------------------------------- CSG helpers
def _segs(r: float) -> int:
    """Circle segments for radius ``r`` (m): about 4 mm chords, clamped to 12-48."""
    return int(np.clip(np.ceil(2 * np.pi * r / 0.004), 12, 48))


def _cyl(h: float, r: float, r_top: float | None = None, center: bool = False) -> M:
    """Cylinder (or frustum) along +z of height ``h``; ``center`` centres it on z = 0."""
    rt = r if r_top is None else r_top
    return M.cylinder(h, r, rt, _segs(max(r, rt)), center)


def _rect(w: float, h: float, x: float = 0.0, y: float = 0.0) -> CS:
    return CS.square((w, h)).translate((x, y))


def _poly(points) -> CS:
    """Cross-section from one simple polygon, whatever its orientation."""
    pts = np.asarray(points, dtype=np.float64)
    area = 0.5 * np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    return CS([pts if area > 0 else pts[::-1]])


def _union(solids) -> M:
    return M.batch_boolean(list(solids), m3d.OpType.Add)


def _minus(solid: M, cutters) -> M:
    cutters = list(cutters)
    return M.batch_boolean([solid, *cutters], m3d.OpType.Subtract) if cutters else solid


def _u(rng, lo: float, hi: float) -> float:
    return q(rng.uniform(lo, hi))


# --------------------------------------------------------------------------- profiles
def _sample_profile(rng) -> dict:
    t = _u(rng, 0.002, 0.006)
    return {"a": _u(rng, 0.015, 0.05), "b": _u(rng, 0.015, 0.05), "t": t, "t2": _u(rng, 0.002, 0.006),
            "lip": _u(rng, 0.004, 0.012), "length": _u(rng, 0.04, 0.15)}


def _profile_builder(kind: str) -> Callable[[dict], M]:
    def build(p: dict) -> M:
        a, b, t, t2 = p["a"], p["b"], p["t"], p["t2"]
        if kind == "l_profile":
            sec = _rect(a, t) + _rect(t2, b)
        elif kind == "t_profile":
            sec = _rect(a, t, 0.0, b - t) + _rect(t2, b, (a - t2) / 2)
        elif kind == "u_profile":
            sec = _rect(a, t) + _rect(t2, b) + _rect(t2, b, a - t2)
        elif kind == "c_channel":
            lip = min(p["lip"], (a - 2 * t2) / 3)
            sec = _rect(a, t) + _rect(t2, b) + _rect(t2, b, a - t2)
            sec = sec + _rect(t2 + lip, t, 0.0, b - t) + _rect(t2 + lip, t, a - t2 - lip, b - t)
        else:  # i_beam
            sec = _rect(a, t) + _rect(a, t, 0.0, b - t) + _rect(t2, b, (a - t2) / 2)
        return M.extrude(sec, p["length"])

    return build


# --------------------------------------------------------------------------- brackets and plates
def _sample_bracket(rng) -> dict:
    w = _u(rng, 0.02, 0.06)
    return {"a": _u(rng, 0.03, 0.08), "b": _u(rng, 0.03, 0.08), "width": w, "t": _u(rng, 0.003, 0.006),
            "hole_r": _u(rng, 0.002, min(0.004, w / 6)), "gusset": bool(rng.random() < 0.5)}


def _build_bracket(p: dict) -> M:
    a, b, w, t, r = p["a"], p["b"], p["width"], p["t"], p["hole_r"]
    body = M.extrude(_rect(a, t) + _rect(t, b), w)  # legs along x and y, width along z
    zs = (w / 4, 3 * w / 4) if p["gusset"] else (w / 2,)
    holes = []
    for z in zs:
        holes.append(_cyl(t + 2 * EPS, r).rotate((-90, 0, 0)).translate((0.7 * a, -EPS, z)))
        holes.append(_cyl(t + 2 * EPS, r).rotate((0, 90, 0)).translate((-EPS, 0.7 * b, z)))
    if p["gusset"]:
        g = 0.5 * min(a, b)
        rib = M.extrude(_poly([(t / 2, t / 2), (g, t / 2), (t / 2, g)]), t).translate((0, 0, (w - t) / 2))
        body = body + rib
    return _minus(body, holes)


def _sample_plate(rng) -> dict:
    length = _u(rng, 0.05, 0.15)
    width = _u(rng, 0.03, min(0.1, length))
    n = int(rng.integers(1, 4))
    return {"length": length, "width": width, "t": _u(rng, 0.003, 0.008), "n_slots": n,
            "slot_w": _u(rng, 0.003, 0.5 * width / (n + 1)), "slot_len": _u(rng, 0.3 * length, 0.6 * length),
            "hole_r": _u(rng, 0.0015, 0.05 * min(length, width)), "corner_holes": bool(rng.random() < 0.6)}


def _build_plate(p: dict) -> M:
    L, W, t, n = p["length"], p["width"], p["t"], p["n_slots"]
    sw, sl = p["slot_w"], p["slot_len"]
    cutters = []
    for k in range(1, n + 1):
        y = W * k / (n + 1)
        ends = [CS.circle(sw / 2, _segs(sw / 2)).translate((x, y)) for x in (L / 2 - sl / 2, L / 2 + sl / 2)]
        cutters.append(M.extrude(CS.batch_hull(ends), t + 2 * EPS).translate((0, 0, -EPS)))
    if p["corner_holes"]:
        m = 0.1 * min(L, W) + p["hole_r"]
        for x, y in ((m, m), (L - m, m), (m, W - m), (L - m, W - m)):
            cutters.append(_cyl(t + 2 * EPS, p["hole_r"]).translate((x, y, -EPS)))
    return _minus(M.cube((L, W, t)), cutters)


def _sample_hinge(rng) -> dict:
    t = _u(rng, 0.002, 0.005)
    return {"length": _u(rng, 0.04, 0.12), "width": _u(rng, 0.02, 0.05), "t": t,
            "knuckle_r": _u(rng, t, 2.0 * t), "n_knuckles": int(rng.integers(1, 4)),
            "hole_r": _u(rng, 0.0015, 0.0025)}


def _build_hinge(p: dict) -> M:
    L, W, t, rk, n = p["length"], p["width"], p["t"], p["knuckle_r"], p["n_knuckles"]
    seg = L / (2 * n - 1)  # knuckles alternate with equal gaps (the other leaf's knuckles)
    knuckles = [_cyl(seg, rk).rotate((0, 90, 0)).translate((2 * k * seg, W, rk)) for k in range(n)]
    body = _union([M.cube((L, W, t)), *knuckles])
    pin = _cyl(L + 2 * EPS, 0.45 * rk).rotate((0, 90, 0)).translate((-EPS, W, rk))
    holes = [_cyl(t + 2 * EPS, p["hole_r"]).translate((x, 0.45 * W, -EPS)) for x in (0.2 * L, 0.5 * L, 0.8 * L)]
    return _minus(body, [pin, *holes])


# --------------------------------------------------------------------------- round parts
def _sample_flange(rng) -> dict:
    R = _u(rng, 0.02, 0.07)
    rh = _u(rng, 0.3 * R, 0.5 * R)
    n = int(rng.integers(4, 9))
    rbc = (rh + R) / 2
    rmax = min(0.25 * (R - rh), 0.3 * np.pi * rbc / n)
    return {"radius": R, "t": _u(rng, 0.004, 0.012), "hub_r": rh, "hub_h": _u(rng, 0.005, 0.025),
            "bore_r": _u(rng, 0.4 * rh, 0.75 * rh), "n_bolts": n, "bolt_circle": q(rbc),
            "bolt_r": _u(rng, min(0.0015, rmax), rmax)}


def _build_flange(p: dict) -> M:
    R, t = p["radius"], p["t"]
    body = _cyl(t, R) + _cyl(t + p["hub_h"], p["hub_r"])
    h = t + p["hub_h"] + 2 * EPS
    cut = [_cyl(h, p["bore_r"]).translate((0, 0, -EPS))]
    for k in range(p["n_bolts"]):
        a = 2 * np.pi * k / p["n_bolts"]
        xy = (p["bolt_circle"] * math.cos(a), p["bolt_circle"] * math.sin(a), -EPS)
        cut.append(_cyl(t + 2 * EPS, p["bolt_r"]).translate(xy))
    return _minus(body, cut)


def _sample_gear(rng) -> dict:
    n = int(rng.integers(12, 41))
    mod = q(rng.uniform(0.03 / (n + 2), min(0.15 / (n + 2), 0.004)), 1e-5)
    root = mod * (n / 2 - 1.25)
    bore = _u(rng, 0.15 * root, 0.35 * root)
    return {"teeth": n, "module": mod, "face": _u(rng, 0.005, 0.025), "bore_r": bore,
            "keyway": bool(rng.random() < 0.5), "hub_r": _u(rng, 1.5 * bore, 0.6 * root) if rng.random() < 0.5 else 0.0,
            "hub_h": _u(rng, 0.004, 0.015), "lightening": bool(root > 0.03 and rng.random() < 0.6)}


def _gear_outline(n: int, mod: float) -> np.ndarray:
    """(6n, 2) tooth outline: root, mid-flank (pitch circle) and tip points of each tooth."""
    r_root, r_pitch, r_tip = mod * (n / 2 - 1.25), mod * n / 2, mod * (n / 2 + 1)
    pitch = 2 * np.pi / n
    # half-widths (radians) at root / pitch / tip: a tapered, roughly involute tooth flank
    half = [(r_root, 0.30 * pitch), (r_pitch, 0.25 * pitch), (r_tip, 0.14 * pitch)]
    pts = []
    for k in range(n):
        c = k * pitch
        for r, h in half:
            pts.append((r, c - h))
        for r, h in reversed(half):
            pts.append((r, c + h))
    pts = np.asarray(pts)
    return np.c_[pts[:, 0] * libm.cos(pts[:, 1]), pts[:, 0] * libm.sin(pts[:, 1])]


def _build_gear(p: dict) -> M:
    face, bore = p["face"], p["bore_r"]
    body = M.extrude(_poly(_gear_outline(p["teeth"], p["module"])), face)
    height = face
    if p["hub_r"] > 0:
        body = body + _cyl(face + p["hub_h"], p["hub_r"])
        height += p["hub_h"]
    cut = [_cyl(height + 2 * EPS, bore).translate((0, 0, -EPS))]
    if p["keyway"]:
        cut.append(M.cube((0.6 * bore, 0.5 * bore, height + 2 * EPS)).translate((0.7 * bore, -0.25 * bore, -EPS)))
    if p["lightening"]:
        r_in = max(bore, p["hub_r"]) + 0.003
        r_out = p["module"] * (p["teeth"] / 2 - 1.25) - 0.004
        rh = min(0.4 * (r_out - r_in), 0.5 * np.pi * (r_in + r_out) / 2 / 5)
        if rh > 0.002:
            for k in range(5):
                a = 2 * np.pi * (k + 0.5) / 5
                rc = (r_in + r_out) / 2
                cut.append(_cyl(face + 2 * EPS, rh).translate((rc * math.cos(a), rc * math.sin(a), -EPS)))
    return _minus(body, cut)


def _sample_pulley(rng) -> dict:
    R = _u(rng, 0.025, 0.07)
    n = int(rng.integers(1, 4))
    return {"radius": R, "width": _u(rng, 0.012 * n, 0.015 + 0.012 * n), "n_grooves": n,
            "depth": _u(rng, 0.003, min(0.01, 0.2 * R)), "bore_r": _u(rng, 0.15 * R, 0.3 * R),
            "recess": bool(rng.random() < 0.5)}


def _build_pulley(p: dict) -> M:
    R, W, n, d, rb = p["radius"], p["width"], p["n_grooves"], p["depth"], p["bore_r"]
    sec = _rect(R - rb, W, rb, 0.0)
    pitch = W / n
    for k in range(n):  # V-grooves cut into the rim, 40-degree-ish flanks
        zc, g = (k + 0.5) * pitch, 0.35 * pitch
        sec = sec - _poly([(R + EPS, zc - g), (R - d, zc - 0.1 * g), (R - d, zc + 0.1 * g), (R + EPS, zc + g)])
    if p["recess"]:  # lighten the web from both faces, leaving hub and rim
        r0, r1, depth = rb + 0.4 * (R - rb), R - d - 0.004, 0.3 * W
        if r1 - r0 > 0.004:
            sec = sec - _rect(r1 - r0, depth + EPS, r0, -EPS) - _rect(r1 - r0, depth + EPS, r0, W - depth)
    return M.revolve(sec, _segs(R))


# --------------------------------------------------------------------------- pipe fittings
def _sample_pipe(rng) -> dict:
    ro = _u(rng, 0.008, 0.025)
    return {"r_out": ro, "wall": _u(rng, 0.0015, min(0.004, 0.3 * ro)), "arm": _u(rng, max(0.015, 1.2 * ro), 0.06),
            "bend": _u(rng, 1.2 * ro, 2.0 * ro), "r2_out": _u(rng, 0.45 * ro, 0.8 * ro), "cone": _u(rng, 0.005, 0.02)}


def _tube_along(axis: str, length: float, r: float, start: float = 0.0) -> M:
    """Cylinder of radius r along +axis ('x', 'y', '-x', '-y'), from ``start`` to start+length."""
    c = _cyl(length, r).translate((0, 0, start))
    rot = {"x": (0, 90, 0), "-x": (0, -90, 0), "y": (-90, 0, 0), "-y": (90, 0, 0)}[axis]
    return c.rotate(rot)


def _pipe_builder(kind: str) -> Callable[[dict], M]:
    arms = {"pipe_tee": ("x", "-x", "y"), "pipe_cross": ("x", "-x", "y", "-y")}

    def build(p: dict) -> M:
        ro, ri, arm = p["r_out"], p["r_out"] - p["wall"], p["arm"]
        if kind == "pipe_elbow":  # quarter torus with straight stubs on both ends
            Rb = p["bend"]
            outer = [M.revolve(CS.circle(ro, _segs(ro)).translate((Rb, 0)), 12, 90.0)]
            inner = [M.revolve(CS.circle(ri, _segs(ri)).translate((Rb, 0)), 12, 90.0)]
            for r, parts, extra in ((ro, outer, 0.0), (ri, inner, EPS)):
                parts.append(_tube_along("-y", arm + extra, r).translate((Rb, 0, 0)))
                parts.append(_tube_along("-x", arm + extra, r).translate((0, Rb, 0)))
            return _minus(_union(outer), [_union(inner)])
        if kind == "pipe_reducer":
            r2o = p["r2_out"]
            r2i = r2o - min(p["wall"], 0.3 * r2o)
            l1, lc = arm, p["cone"]
            return M.revolve(_poly([(ri, 0), (ro, 0), (ro, l1), (r2o, l1 + lc), (r2o, 2 * l1 + lc),
                                    (r2i, 2 * l1 + lc), (r2i, l1 + lc), (ri, l1)]), _segs(ro))
        outer = _union([_tube_along(a, arm, ro) for a in arms[kind]])
        inner = _union([_tube_along(a, arm + EPS, ri) for a in arms[kind]])
        return _minus(outer, [inner])

    return build


# --------------------------------------------------------------------------- fasteners and shafts
def _sample_nut(rng) -> dict:
    s = _u(rng, 0.026, 0.06)  # across flats; across corners = s / cos 30 deg >= 3 cm
    return {"across_flats": s, "height": _u(rng, 0.5 * s, 0.9 * s), "bore_r": _u(rng, 0.25 * s, 0.35 * s),
            "chamfer": bool(rng.random() < 0.6)}


def _build_nut(p: dict) -> M:
    s, h = p["across_flats"], p["height"]
    rc = s / np.sqrt(3.0)  # circumradius of the hexagon
    body = M.extrude(CS.circle(rc, 6), h)
    if p["chamfer"]:  # 30-degree chamfer on both faces, as on real nuts
        c = 0.15 * h
        body = body ^ M.revolve(_poly([(0, 0), (0.92 * rc, 0), (rc + EPS, c), (rc + EPS, h - c),
                                       (0.92 * rc, h), (0, h)]), 48)
    return _minus(body, [_cyl(h + 2 * EPS, p["bore_r"]).translate((0, 0, -EPS))])


def _sample_washer(rng) -> dict:
    ro = _u(rng, 0.015, 0.04)
    return {"r_out": ro, "r_in": _u(rng, 0.3 * ro, 0.55 * ro), "t": _u(rng, 0.002, 0.006)}


def _build_washer(p: dict) -> M:
    ring = CS.circle(p["r_out"], _segs(p["r_out"])) - CS.circle(p["r_in"], _segs(p["r_in"]))
    return M.extrude(ring, p["t"])


def _sample_shaft(rng) -> dict:
    n = int(rng.integers(1, 4))
    radii = sorted((_u(rng, 0.005, 0.02) for _ in range(n)), reverse=True)
    # section length fractions: at least 0.25 / (1 + 0.25 n) each, so no step degenerates
    fractions = [q((0.25 + f) / (1 + 0.25 * n), 0.01) for f in rng.dirichlet(np.full(n, 3.0))]
    return {"length": _u(rng, 0.06, 0.15), "radii": [q(r) for r in radii], "fractions": fractions,
            "key_frac": _u(rng, 0.3, 0.7)}


def _build_shaft(p: dict) -> M:
    L, radii, fr = p["length"], p["radii"], p["fractions"]
    fr = np.asarray(fr) / np.sum(fr)
    bounds = np.r_[0.0, np.cumsum(fr)] * L
    # each step overlaps the next by EPS so the union is one body without coplanar contact faces
    overlap = [EPS] * (len(radii) - 1) + [0.0]
    steps = [_cyl(bounds[k + 1] - bounds[k] + overlap[k], r).translate((0, 0, bounds[k])) for k, r in enumerate(radii)]
    body = _union(steps)
    r, z0, z1 = radii[0], bounds[0], bounds[1]  # keyway on the thickest section
    kl = p["key_frac"] * (z1 - z0)
    key = M.cube((0.3 * r + EPS, 0.5 * r, kl)).translate((0.7 * r, -0.25 * r, z0 + (z1 - z0 - kl) / 2))
    return _minus(body, [key])


# --------------------------------------------------------------------------- registry and API
_PROFILES = ("l_profile", "t_profile", "u_profile", "c_channel", "i_beam")

#: family name -> (sample(rng) -> params, build(params) -> Manifold); parts cycle in this order.
FAMILIES: dict[str, tuple[Callable, Callable[[dict], M]]] = {
    **{k: (_sample_profile, _profile_builder(k)) for k in _PROFILES},
    "angle_bracket": (_sample_bracket, _build_bracket),
    "slotted_plate": (_sample_plate, _build_plate),
    "hinge_leaf": (_sample_hinge, _build_hinge),
    "flange": (_sample_flange, _build_flange),
    "spur_gear": (_sample_gear, _build_gear),
    "pulley": (_sample_pulley, _build_pulley),
    **{k: (_sample_pipe, _pipe_builder(k)) for k in ("pipe_elbow", "pipe_tee", "pipe_cross", "pipe_reducer")},
    "hex_nut": (_sample_nut, _build_nut),
    "washer": (_sample_washer, _build_washer),
    "keyed_shaft": (_sample_shaft, _build_shaft),
}

_MIN_EXTENT, _MAX_EXTENT = 0.03, 0.15


def sample_part(family: str, rng: np.random.Generator | int) -> dict:
    """Draw parameters for one part of ``family`` (see :data:`FAMILIES`)."""
    if family not in FAMILIES:
        raise KeyError(f"mechanical family {family!r} unknown; known: {sorted(FAMILIES)}")
    return FAMILIES[family][0](as_generator(rng))


def build_part(family: str, params: dict) -> M:
    """Build the manifold3d solid of ``family`` with ``params`` (metres)."""
    if family not in FAMILIES:
        raise KeyError(f"mechanical family {family!r} unknown; known: {sorted(FAMILIES)}")
    return FAMILIES[family][1](params)


def mechanical_parts(n: int = 120, rng: np.random.Generator | int = 0) -> list[Shape]:
    """Generate ``n`` mechanical parts, cycling through :data:`FAMILIES` in order.

    Part ``i`` belongs to family ``i mod len(FAMILIES)`` and draws its own seed from ``rng``.
    Parameters whose part would have a largest extent outside 3-15 cm are redrawn from that
    part's own generator (deterministic).

    Returns:
        Shapes named ``<family>_<i:03d>``, ``category`` the family name, each one watertight
        single-component solid.
    """
    names = list(FAMILIES)
    shapes = []
    for i, seed in enumerate(draw_seeds(rng, n)):
        family = names[i % len(names)]
        gen = np.random.default_rng(seed)
        for _attempt in range(50):
            params = sample_part(family, gen)
            solid = build_part(family, params)
            lo, hi = solid.bounding_box()[:3], solid.bounding_box()[3:]
            if _MIN_EXTENT <= max(np.subtract(hi, lo)) <= _MAX_EXTENT:
                break
        else:  # pragma: no cover - parameter ranges make this practically unreachable
            raise ValueError(f"mechanical_parts: {family}_{i:03d} (seed {seed}) never fit 3-15 cm")
        shapes.append(
            shape_from_manifold(f"{family}_{i:03d}", solid, generator=f"mechanical.{family}",
                                params=params, seed=seed, category=family)
        )
    return shapes
