"""Kitchen procedural objects (docs/method/datasets.md): concave bowls and flat boards.

* Bowls are solids of revolution: a closed 2-D wall profile (outer curve, rim/lip, inner curve,
  optional foot ring) in the ``(r, z)`` half-plane, revolved about ``z`` with manifold3d. The
  inner curve is the outer one offset inwards by the wall thickness (a polygon offset, so the
  wall has that thickness normal to the surface, not just horizontally), which keeps the wall
  solid and closed for every profile. Each bowl sits upright, axis on ``z``, lowest point at
  ``z = 0``.
* Boards are flat rectangular slabs (optionally with rounded corners), FLB corner at the
  origin; they are exactly convex, so ``Shape.parts`` is the board itself.

Fruit come from the General source, not from here.
"""

from __future__ import annotations

import manifold3d as m3d
import numpy as np

from packbench import _libm as libm
from packbench.build.procedural import draw_seeds, manifold_to_arrays, q, shape_from_manifold
from packbench.types import Shape

__all__ = ["BOWL_PROFILES", "bowls", "boards", "build_bowl", "sample_bowl_params", "build_board"]

#: Outer-wall profile families; each maps s = z / H in [0, 1] to a blend in [0, 1] between the
#: base radius (s = 0) and the rim radius (s = 1).
BOWL_PROFILES = ("hemispherical", "conical", "flat", "flared")

_MAX_HULL_RATIO = 0.55  # bowls whose volume exceeds this fraction of their hull are resampled
_CURVE_SAMPLES = 14
_SEGMENTS = 40


def _profile_blend(kind: str, s: np.ndarray, p: float) -> np.ndarray:
    """Radius blend factor in [0, 1] of the outer wall at relative heights ``s`` (monotone)."""
    if kind == "hemispherical":  # quarter ellipse: vertical tangent at the rim
        return np.sqrt(1.0 - (1.0 - s) ** 2)
    if kind == "conical":
        return s
    if kind == "flat":  # superellipse corner: a flat floor turning into steep walls
        return libm.power(1.0 - libm.power(1.0 - s, p), 1.0 / p)
    if kind == "flared":  # walls that open out towards the rim
        return libm.power(s, p)
    raise ValueError(f"bowl profile: unknown kind {kind!r}; known: {BOWL_PROFILES}")


def sample_bowl_params(rng: np.random.Generator) -> dict:
    """Draw one bowl's parameters (metres), rounded to 0.1 mm so the record rebuilds it exactly.

    Ranges: outer rim radius 4-9 cm, height 0.45-0.95 of it, wall thickness 3-8 mm (at most a
    tenth of the radius so small bowls stay concave), lip width 0-1.2 cm, optional foot ring.
    """
    kind = BOWL_PROFILES[int(rng.integers(len(BOWL_PROFILES)))]
    radius = rng.uniform(0.04, 0.09)
    base_frac = {"hemispherical": (0.0, 0.3), "conical": (0.3, 0.6), "flat": (0.55, 0.8), "flared": (0.3, 0.5)}
    params = {
        "profile": kind,
        "radius": q(radius),
        "height": q(radius * rng.uniform(0.45, 0.95)),
        "base_radius": q(radius * rng.uniform(*base_frac[kind])),
        "exponent": q(rng.uniform(2.0, 4.0) if kind == "flat" else rng.uniform(1.6, 2.5), 0.01),
        "wall": q(rng.uniform(0.003, min(0.008, 0.1 * radius))),
        "lip_width": q(rng.uniform(0.0, 0.012) if rng.random() < 0.6 else 0.0),
    }
    params["lip_thickness"] = q(params["wall"] * rng.uniform(0.8, 1.5))
    if rng.random() < 0.6:
        foot_outer = max(params["base_radius"], 0.35 * radius) * rng.uniform(0.6, 0.95)
        params["foot"] = {
            "radius": q(foot_outer),
            "width": q(rng.uniform(0.003, 0.006)),
            "height": q(rng.uniform(0.003, 0.008)),
        }
    else:
        params["foot"] = None
    return params


def _outer_curve(params: dict) -> tuple[np.ndarray, np.ndarray]:
    """Outer wall samples ``(r, z)``, each ``(_CURVE_SAMPLES,)``, from the base (z=0) to the rim."""
    s = np.linspace(0.0, 1.0, _CURVE_SAMPLES)
    blend = _profile_blend(params["profile"], s, params["exponent"])
    r = params["base_radius"] + (params["radius"] - params["base_radius"]) * blend
    return r, s * params["height"]


def _bowl_section(params: dict) -> m3d.CrossSection:
    """The closed wall profile in the (r, z) plane (x = r >= 0, y = z) to be revolved."""
    r, z = _outer_curve(params)
    height, wall = params["height"], params["wall"]
    # A mirrored (full-width) outer silhouette, extended straight up above the rim, so that its
    # inward offset (the cavity) shrinks only away from the outer wall and floor, not away from
    # the axis or the rim line.
    extra = 4.0 * wall + 0.01
    right = list(zip(r, z)) + [(r[-1], height + extra)]
    left = [(-x, y) for x, y in reversed(right)]
    pts = np.array(right + left, dtype=np.float64)
    pts = pts[np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-12]]
    outer = m3d.CrossSection([pts])
    if outer.area() <= 0.0:  # wrong orientation for the Positive fill rule
        outer = m3d.CrossSection([pts[::-1]])
    cavity = outer.offset(-wall, m3d.JoinType.Miter, 2.0)
    big = 10.0 * params["radius"]
    below_rim = m3d.CrossSection.square((big, big + height)).translate((0.0, -big))
    solid = outer ^ below_rim
    lip_w, lip_t = params["lip_width"], params["lip_thickness"]
    if lip_w > 0.0:
        lip = m3d.CrossSection.square((wall + lip_w, lip_t)).translate((r[-1] - wall, height - lip_t))
        solid = solid + lip
    foot = params["foot"]
    if foot:
        # Ring top at the outer wall's height over the ring's outer edge: the ring then overlaps
        # the wall everywhere; any part reaching into the cavity is removed with it below.
        top = float(np.interp(foot["radius"], r, z))
        ring = m3d.CrossSection.square((foot["width"], top + foot["height"])).translate(
            (foot["radius"] - foot["width"], -foot["height"])
        )
        solid = solid + ring
    return solid - cavity


def build_bowl(params: dict) -> m3d.Manifold:
    """Revolve the bowl profile of ``params`` (see :func:`sample_bowl_params`) into a solid.

    Returns:
        The bowl, axis along ``z``, lowest point at ``z = 0``, metres.
    """
    solid = m3d.Manifold.revolve(_bowl_section(params), _SEGMENTS)
    zmin = solid.bounding_box()[2]
    return solid.translate((0.0, 0.0, -zmin))


def bowls(n: int = 54, rng: np.random.Generator | int = 0) -> list[Shape]:
    """Generate ``n`` concave bowls (Kitchen category ``"bowl"``).

    Each bowl draws its own seed from ``rng``; parameters whose solid is not clearly concave
    (volume above 55% of its convex hull's, which happens for thick, shallow walls) are redrawn
    from that same per-bowl generator, so the result stays deterministic.

    Args:
        n: number of bowls.
        rng: generator or integer seed.

    Returns:
        Shapes ``bowl_000 ...``, each one watertight solid with ``category="bowl"``.
    """
    shapes = []
    for i, seed in enumerate(draw_seeds(rng, n)):
        gen = np.random.default_rng(seed)
        for _attempt in range(50):
            params = sample_bowl_params(gen)
            solid = build_bowl(params)
            if solid.volume() < _MAX_HULL_RATIO * solid.hull().volume():
                break
        else:  # pragma: no cover - the ranges above make this practically unreachable
            raise ValueError(f"bowls: bowl_{i:03d} (seed {seed}) found no concave parameters in 50 draws")
        shapes.append(
            shape_from_manifold(
                f"bowl_{i:03d}", solid, generator="kitchen.bowl", params=params, seed=seed, category="bowl"
            )
        )
    return shapes


# --------------------------------------------------------------------------- boards
def build_board(params: dict) -> m3d.Manifold:
    """A ``length x width x thickness`` slab (metres), optional corner radius, FLB at the origin."""
    length, width, thick, rad = params["length"], params["width"], params["thickness"], params["corner_radius"]
    if rad > 0.0:
        core = m3d.CrossSection.square((length - 2 * rad, width - 2 * rad)).translate((rad, rad))
        section = core.offset(rad, m3d.JoinType.Round, 2.0, 32)
    else:
        section = m3d.CrossSection.square((length, width))
    return m3d.Manifold.extrude(section, thick)


def boards(n: int = 20, rng: np.random.Generator | int = 0) -> list[Shape]:
    """Generate ``n`` flat boards of random size (Kitchen category ``"board"``).

    Length 10-28 cm, width 6-18 cm (never more than the length), thickness 0.8-2.5 cm; half of
    them get rounded corners of radius 0.5-2 cm (at most a quarter of the width). A board is
    convex, so ``Shape.parts`` is the board mesh itself.

    Args:
        n: number of boards.
        rng: generator or integer seed.
    """
    shapes = []
    for i, seed in enumerate(draw_seeds(rng, n)):
        gen = np.random.default_rng(seed)
        length = gen.uniform(0.10, 0.28)
        width = gen.uniform(0.06, min(0.18, length))
        params = {
            "length": q(length),
            "width": q(width),
            "thickness": q(gen.uniform(0.008, 0.025)),
            "corner_radius": q(gen.uniform(0.005, min(0.02, width / 4))) if gen.random() < 0.5 else 0.0,
        }
        solid = build_board(params)
        part = manifold_to_arrays(solid)
        shapes.append(
            shape_from_manifold(
                f"board_{i:03d}",
                solid,
                generator="kitchen.board",
                params=params,
                seed=seed,
                category="board",
                parts=(part,),
            )
        )
    return shapes
