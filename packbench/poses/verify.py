"""Simulator check of planar-stable poses: drop each pose on a plane, keep the ones that stay put.

The check is docs/method/data-preparation.md#simulator-check.

Each pose is released ``drop_height_m`` above a flat floor (its convex parts' lowest point at
that height, the centre of mass over the middle of the floor), simulated for exactly
``sim_time_s`` with :class:`packbench.env.sim.PackingSim` (so verification and packing share one
way of building bodies and one set of physics settings), and then compared with the released
pose: ``drift_m`` is the horizontal displacement of the centre of mass and ``rotation_rad`` the
angle of the relative rotation. The full duration is always simulated (no early exit), because a
pose near a knife edge starts to topple slowly and would pass a speed test at first.

A perfectly symmetric drop keeps even a cube balanced on its edge (measured: 0 rad after 1.5 s),
so each pose is also released tilted by ``tilt_rad`` (1 degree) about the world x and y axes,
its lowest point touching the plane: a resting face rocks back to the nominal pose, an edge or
vertex balance falls over. (Tilted *and* dropped 2 mm, the edge-first impact alone toppled a
genuinely stable pose: BlockOut's V-tromino standing on one cube, its centre of mass 1 cm from
the support edge at 7 cm height.) The evidence is the worst of the drops (largest drift,
rotation and settle time); stable means every drop stayed within tolerance and the simulation
stayed sane.

Deterministic: one fresh DIRECT world per call and one fixed sequence of operations, so the same
input gives the same numbers; each pose starts from the same empty world state.
"""

from __future__ import annotations

import math
import os
from dataclasses import replace
from typing import Sequence

import numpy as np

from packbench.config import SimConfig, VerifyConfig
from packbench.types import Container, PoseEvidence, StablePose

__all__ = ["verify_poses", "keep_verified", "rotation_angle"]

Part = tuple[np.ndarray, np.ndarray]


#: The physics pose verification runs with. Verification decides which poses a dataset keeps, so
#: it stays on the settings the recipes were built with (Bullet's friction cone, parts as
#: decomposed) when the packing defaults change: a rebuild then gives the same content hash.
VERIFY_SIM = SimConfig(cone_friction=True, merge_parts=False)


def rotation_angle(r0: np.ndarray, r1: np.ndarray) -> float:
    """Angle (radians, in [0, pi]) of the rotation taking (3, 3) ``r0`` to (3, 3) ``r1``."""
    c = (np.trace(np.asarray(r0).T @ np.asarray(r1)) - 1.0) / 2.0
    return float(math.acos(min(1.0, max(-1.0, c))))


def verify_poses(
    parts: Sequence[Part] | str | os.PathLike,
    volume: float,
    poses: Sequence[StablePose],
    cfg: VerifyConfig = VerifyConfig(),
    sim_cfg: SimConfig = VERIFY_SIM,
) -> list[StablePose]:
    """Drop every pose on a plane in PyBullet and attach the measured evidence.

    Args:
        parts: the object's convex parts ``[(vertices (n, 3) metres, faces (m, 3)), ...]`` in
            its mesh frame (centre of mass at the origin), or a parts OBJ file.
        volume: object volume, m^3 (sets the mass; irrelevant to the outcome on a plane).
        poses: poses whose ``transform`` (4, 4) puts the mesh resting on ``z = 0``.
        cfg: tolerances, duration, time step, drop height, friction.
        sim_cfg: remaining physics settings (world scale, margins, solver); its mode, time
            step, friction and durations are overridden from ``cfg``.

    Returns:
        The poses in input order, each with ``evidence`` set; with ``cfg.enabled`` False the
        input poses unchanged (no evidence).
    """
    if not cfg.enabled:
        return list(poses)
    if not poses:
        return []
    from packbench.datasets.meshio import read_parts_obj
    from packbench.env.sim import PackingSim

    if isinstance(parts, (str, os.PathLike)):
        parts = read_parts_obj(parts)
    points = np.concatenate([np.asarray(v, dtype=np.float64) for v, _ in parts])
    radius = float(np.linalg.norm(points, axis=1).max())
    span = max(0.5, 8.0 * radius)  # floor well beyond any drift or topple of the object
    scfg = replace(
        sim_cfg, mode="full", time_step_s=cfg.time_step_s, friction=cfg.friction,
        min_sim_time_s=cfg.sim_time_s, max_sim_time_s=cfg.sim_time_s,
    )
    out = []
    with PackingSim(Container(span, span, span), scfg, walls=False) as sim:
        for k, pose in enumerate(poses):
            ref = _release_transform(pose.transform, points, span, k)
            drops = [_drop(sim, parts, volume, ref, ref, cfg.drop_height_m, cfg)]
            if cfg.tilt_rad > 0:  # released touching the plane: a rock, not an edge-first impact
                drops += [_drop(sim, parts, volume, ref, _tilted(ref, axis, cfg.tilt_rad, points), 0.0, cfg)
                          for axis in (0, 1)]
            drift, angle, settle_time, stable = zip(*drops)  # the worst drop is the evidence
            note = KNIFE_EDGE_NOTE if pose.knife_edge and not all(stable) else ""
            evidence = PoseEvidence(max(drift), max(angle), max(settle_time), all(stable), note)
            out.append(replace(pose, evidence=evidence))
    return out


def _drop(sim, parts, volume, ref: np.ndarray, start: np.ndarray, lift: float, cfg: VerifyConfig):
    """Release at ``start`` lifted by ``lift`` metres and simulate.

    Returns:
        ``(drift m, rotation rad, settle time s, stable)`` relative to the nominal resting
        transform ``ref``.
    """
    body = sim.add_object(parts, volume, start, "object", clearance_m=lift)
    res = sim.settle(body)
    final = sim.object_transform(body)
    sim.remove_object(body)
    drift = float(np.linalg.norm(final[:2, 3] - ref[:2, 3]))
    angle = rotation_angle(ref[:3, :3], final[:3, :3])
    stable = (not res.unstable and np.isfinite(drift) and drift <= cfg.max_drift_m
              and angle <= cfg.max_rotation_rad)
    return drift, angle, float(res.rest_time_s if res.settled else res.sim_time_s), bool(stable)


def _tilted(ref: np.ndarray, axis: int | None, tilt: float, points: np.ndarray) -> np.ndarray:
    """``ref`` rotated by ``tilt`` about the world axis ``axis`` (0 = x, 1 = y) through the centre of mass.

    The result is lowered back onto ``z = 0``; ``axis=None`` returns ``ref``.
    """
    if axis is None:
        return ref
    c, s = math.cos(tilt), math.sin(tilt)
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]] if axis == 0 else [[c, 0, s], [0, 1, 0], [-s, 0, c]])
    T = ref.copy()
    T[:3, :3] = R @ ref[:3, :3]
    T[2, 3] = -float((points @ T[:3, :3].T)[:, 2].min())
    return T


def _release_transform(transform: np.ndarray, points: np.ndarray, span: float, index: int) -> np.ndarray:
    """The pose moved so its parts' lowest point is on ``z = 0``, centre of mass over the floor's middle.

    The parts may reach slightly below the watertight mesh, hence the parts, not the mesh.
    """
    T = np.array(transform, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"verify_poses: pose {index} transform must be a finite 4x4 matrix")
    z = points @ T[:3, :3].T
    T[:3, 3] = [span / 2, span / 2, -float(z[:, 2].min())]
    return T


#: evidence note of a knife-edge pose that the simulator check saw topple but that is kept
KNIFE_EDGE_NOTE = ("knife edge: the centre of mass lies over the edge of the support face, so a drop "
                   "may topple; kept because stable.keep_knife_edges admits the balance points of an "
                   "axis-aligned pose set (BlockOut's Z tetromino standing on its end)")


def keep_verified(poses: Sequence[StablePose]) -> list[StablePose]:
    """The poses whose simulator evidence says stable (or that are admitted knife edges), in order.

    Raises:
        ValueError: naming the first pose that carries no evidence (run :func:`verify_poses`
            first, or skip this step when verification is disabled).
    """
    for k, pose in enumerate(poses):
        if pose.evidence is None:
            raise ValueError(f"keep_verified: pose {k} has no simulator evidence; run verify_poses first")
    return [pose for pose in poses if pose.evidence.stable or pose.knife_edge]
