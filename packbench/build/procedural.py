"""Procedural shape generators: BlockOut polycubes here, Kitchen and mechanical parts alongside.

Every generator returns :class:`packbench.types.Shape` objects whose meshes are single,
watertight, manifold solids of positive volume (built with manifold3d CSG, which only ever
outputs closed 2-manifolds, and checked again with trimesh). Lengths are metres.

Randomness is explicit: each generator takes a :class:`numpy.random.Generator` or an integer
seed. From it, every object draws its own integer seed, and all of that object's parameters come
from ``numpy.random.default_rng(seed)``; the provenance records the generator name, the
parameters (rounded to 0.1 mm / 1e-4 before use, so the recorded values rebuild the exact mesh)
and that seed. The same seed therefore gives bit-identical vertices.

Module layout (files stay small):

* this module: shared helpers and :func:`blockout_pieces` (docs/method/datasets.md);
* :mod:`packbench.build.procedural_kitchen`: :func:`bowls`, :func:`boards`;
* :mod:`packbench.build.procedural_mech`: :func:`mechanical_parts`.

The other two import the helpers of this one; nothing here imports them back.
"""

from __future__ import annotations

import manifold3d as m3d
import numpy as np

from packbench.types import Shape

__all__ = [
    "BLOCKOUT_CELLS",
    "PROCEDURAL_LICENCE",
    "blockout_pieces",
    "as_generator",
    "draw_seeds",
    "q",
    "check_solid",
    "manifold_to_arrays",
    "shape_from_manifold",
]

#: Licence of everything generated here (we author the geometry, so it is public domain).
PROCEDURAL_LICENCE = "CC0-1.0"

#: BlockOut pieces as (x, y) cells of one layer of cubes, in the order of docs/method/datasets.md#blockout.
BLOCKOUT_CELLS: dict[str, tuple[tuple[int, int], ...]] = {
    "monocube": ((0, 0),),
    "domino": ((0, 0), (1, 0)),
    "i3": ((0, 0), (1, 0), (2, 0)),
    "square": ((0, 0), (1, 0), (0, 1), (1, 1)),
    "v3": ((0, 0), (1, 0), (0, 1)),
    "l4": ((0, 0), (1, 0), (2, 0), (0, 1)),
    "t4": ((0, 0), (1, 0), (2, 0), (1, 1)),
    "z4": ((0, 0), (1, 0), (1, 1), (2, 1)),
}

# --------------------------------------------------------------------------- shared helpers
def as_generator(rng: np.random.Generator | int) -> np.random.Generator:
    """Return ``rng`` itself, or a new PCG64 generator seeded with the integer ``rng``.

    Raises:
        TypeError: for anything else (in particular ``None``: global/OS entropy is never used,
            so that every dataset is reproducible).
    """
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise TypeError(f"procedural: rng must be a numpy.random.Generator or an int seed, got {rng!r}")


def draw_seeds(rng: np.random.Generator | int, n: int) -> list[int]:
    """Draw ``n`` per-object integer seeds in ``[0, 2**31)`` from ``rng`` (advances it)."""
    gen = as_generator(rng)
    return [int(s) for s in gen.integers(0, 2**31, size=n)]


def q(x: float, step: float = 1e-4) -> float:
    """Round a sampled parameter to ``step`` so that the recorded value rebuilds the same mesh."""
    return float(round(round(float(x) / step) * step, 10))


def manifold_to_arrays(solid: m3d.Manifold) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(n, 3) float64`` (metres) and faces ``(m, 3) int64`` of a manifold3d solid."""
    mesh = solid.to_mesh64()
    v = np.ascontiguousarray(np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3])
    f = np.ascontiguousarray(np.asarray(mesh.tri_verts, dtype=np.int64).reshape(-1, 3))
    return v, f


def check_solid(name: str, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Raise ``ValueError`` naming ``name`` unless the mesh is one watertight positive volume.

    Args:
        name: object id used in the message.
        vertices: (n, 3) float64, metres.
        faces: (m, 3) int64.
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if not mesh.is_watertight:
        raise ValueError(f"procedural shape {name!r}: mesh is not watertight")
    if not mesh.is_volume or mesh.volume <= 0.0:
        raise ValueError(f"procedural shape {name!r}: mesh is not a positive-volume solid")


def shape_from_manifold(
    name: str,
    solid: m3d.Manifold,
    *,
    generator: str,
    params: dict,
    seed: int | None,
    category: str | None,
    parts: tuple[tuple[np.ndarray, np.ndarray], ...] | None = None,
) -> Shape:
    """Validate a manifold3d solid and wrap it as a :class:`Shape` with procedural provenance.

    Args:
        name: object id (filesystem-safe).
        solid: the CSG result, metres.
        generator: generator id recorded in the provenance (e.g. ``"kitchen.bowl"``).
        params: JSON-serialisable parameters that rebuild ``solid``.
        seed: the per-object seed the parameters were drawn from (None when deterministic).
        category: label stored on the shape.
        parts: convex parts, when known exactly.

    Raises:
        ValueError: naming the object, when the solid is empty, invalid, not exactly one
            connected body, or not watertight.
    """
    status = solid.status()
    if status != m3d.Error.NoError:
        raise ValueError(f"procedural shape {name!r}: manifold3d status {status}")
    if solid.is_empty() or solid.volume() <= 0.0:
        raise ValueError(f"procedural shape {name!r}: empty or zero-volume solid")
    n_bodies = len(solid.decompose())
    if n_bodies != 1:
        raise ValueError(f"procedural shape {name!r}: {n_bodies} disconnected bodies, expected 1")
    v, f = manifold_to_arrays(solid)
    check_solid(name, v, f)
    provenance = {"kind": "procedural", "generator": generator, "params": params, "seed": seed}
    return Shape(
        name=name,
        vertices=v,
        faces=f,
        provenance=provenance,
        licence=PROCEDURAL_LICENCE,
        parts=parts,
        category=category,
    )


# --------------------------------------------------------------------------- BlockOut (docs/method/datasets.md)
def _cube_part(x0: float, y0: float, cube: float) -> tuple[np.ndarray, np.ndarray]:
    """One axis-aligned cube ``[x0, x0+cube] x [y0, y0+cube] x [0, cube]`` as (8 verts, 12 tris)."""
    v, f = manifold_to_arrays(m3d.Manifold.cube((cube, cube, cube)).translate((x0, y0, 0.0)))
    return v, f


def blockout_pieces(cube: float = 0.06) -> list[Shape]:
    """The 8 flat BlockOut polycubes of docs/method/datasets.md, one watertight solid each.

    Each piece is the manifold3d union of its cubes (cells ``(x, y)`` of :data:`BLOCKOUT_CELLS`,
    all in the layer ``0 <= z <= cube``), with the front-left-bottom corner at the origin. The
    union merges shared faces, so no internal faces remain and the mesh is a closed 2-manifold;
    its volume is exactly ``k * cube**3`` for a ``k``-cube piece. ``Shape.parts`` holds the
    individual cubes (each exactly convex) so no convex decomposition is needed.

    Args:
        cube: cube edge length, metres (the recipe uses blockout.cell_m, 0.059).

    Returns:
        Shapes named ``monocube, domino, i3, square, v3, l4, t4, z4`` (category None).

    Raises:
        ValueError: when ``cube`` is not positive.
    """
    if not cube > 0.0:
        raise ValueError(f"blockout_pieces: cube edge must be positive, got {cube!r}")
    pieces = []
    for name, cells in BLOCKOUT_CELLS.items():
        parts = tuple(_cube_part(x * cube, y * cube, cube) for x, y in cells)
        cubes = [m3d.Manifold.cube((cube, cube, cube)).translate((x * cube, y * cube, 0.0)) for x, y in cells]
        solid = m3d.Manifold.batch_boolean(cubes, m3d.OpType.Add)
        params = {"cells": [list(c) for c in cells], "cube": float(cube)}
        pieces.append(
            shape_from_manifold(
                name, solid, generator="blockout", params=params, seed=None, category=None, parts=parts
            )
        )
    return pieces
