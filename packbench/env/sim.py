"""PyBullet physics of the packing bin: bodies from convex parts, settling, heightmaps, images.

Everything entering or leaving :class:`PackingSim` is in metres, seconds and radians. A pose is
the 4x4 transform of an object's mesh frame (centre of mass at its origin) in the world; the bin
spans ``[0, Sx] x [0, Sy] x [0, Sz]``, the floor's top face is ``z = 0``, the walls are 5 cm thick
and Sz + 10 cm tall, and the floor extends well beyond them (a fallen object lands and is then
reported out of bounds). Every setting is a :class:`~packbench.config.SimConfig` field; the
measurements behind the defaults are in ``benchmarks/results/environment.md``.

* **Scale.** Lengths inside PyBullet are metres times ``world_scale`` (10), gravity scaled alike
  so time, masses and friction stay real: Bullet's speculative-contact distance is fixed in its
  own units (0.02), which would be 2 cm of phantom contacts at scale 1. Hull margins are
  ``collision_margin_m`` (0.1 mm) instead of Bullet's inflated default.
* **Solver.** 50 iterations and contact ERP 0.2 (Bullet's defaults) keep penetrations in a
  settled pile below ~0.1 mm; friction anchors stop resting objects from creeping. Friction is
  Bullet's two clamped directions unless ``cone_friction`` asks for the exact cone.
* **Bodies** are single rigid bodies in maximal coordinates whose frame is the principal inertia
  frame at the centre of mass (exact uniform-density inertia). The collision shape is the
  compound of the object's convex parts, written as one OBJ with an ``o`` group per hull
  (PyBullet takes no in-memory vertex lists for a compound) and cached per object name; parts
  whose union is convex can be fused first (``merge_parts``): the same solid, fewer contacts.
  What a shape's build computes from a parts file (inertia, hulls, face planes, the OBJ) is
  also kept under ``<data root>/cache/shapes/``, so other processes and runs read it back;
  the OBJ PyBullet reads is a file there named by its text's hash, which PyBullet parses once
  per process however many worlds load it.
* **Settle rule** (:meth:`PackingSim.settle`): step ``check_every`` steps at a time; the scene
  is at rest once every checked body is below ``linear_speed_tol`` and ``angular_speed_tol`` on
  ``rest_checks`` consecutive checks, after at least ``min_sim_time_s``; ``max_sim_time_s`` caps
  it. Checked bodies: every awake one in ``full`` mode (all of them with ``sleep`` off), only
  the new one in ``partial`` mode (which then freezes it: mass 0 and Bullet's static collision
  group, so frozen pairs are never collided), none in ``kinematic`` mode.
* **Sleeping** (``sleep``, full mode): after a settle every still body (below ``sleep_speed``
  and ``sleep_spin``) is made static until a neighbour moves, and a body still creeping stays
  awake; the next settle wakes the sleeping bodies within ``wake_pad_m`` of the new object (or
  of a removed one), and during the settle any simulated body that has moved more than
  ``wake_move_m`` wakes those beside it, at the step it happens (see :class:`_Watch`
  for the cheap tests). A sleeping body is frozen the same way as in ``partial`` mode, so a
  resting pile costs neither integration nor contacts. :meth:`PackingSim.reset` builds a new
  world, so an episode never depends on the episodes before it.
* **Instability**: a speed above ``unstable_speed``, or a kinetic energy above
  ``unstable_energy_factor`` x (potential energy released since the drop + that of a 5 mm drop
  of the new body), means Bullet is injecting energy (deep initial overlap, solver blow-up).
* **Heightmap** by top-down ``rayTestBatch`` through the cell centres, in chunks of 8192 rays
  (a batch of exactly 16384 loses one answer), or, with ``rays = "exact"``, from the objects'
  face planes (:mod:`packbench.env.rays`). :meth:`PackingSim.rescan` re-casts only the cells
  under objects that arrived, left or moved more than ``rescan_tol_m`` since their last scan.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from packbench.config import SimConfig
from packbench.env._bullet import (
    CollisionShape,
    Part,
    build_shape,
    colour,
    import_pybullet,
    load_shape,
    mass_properties,
    matrices_from_quats,
    matrix_from_one_quat,
    matrix_from_quat,
    quat_from_matrix,
)
from packbench.paths import cache_root
from packbench.types import Container

__all__ = ["PackingSim", "SettleResult", "ObjectState", "import_pybullet", "mass_properties"]

_GRAVITY = 9.81
_RAY_CHUNK = 8192  # PyBullet's batch limit is 16384 rays, and a full batch loses one answer
_STATIC_GROUP, _STATIC_MASK = 2, -1 ^ 2  # Bullet's StaticFilter and AllFilter ^ StaticFilter
_DYNAMIC_GROUP, _DYNAMIC_MASK = 1, -1  # Bullet's DefaultFilter and AllFilter


class _Watch:
    """The simulated bodies of a settle: which moved more than a distance, and what they reach.

    A body moved when some hull vertex is more than the distance from where it was when it
    joined the settle. The exact test transforms every vertex; a bound on it needs only the
    pose: no point of the body moved more than ``|t - t0| + 2 r |q - q0|`` (r the hull's radius
    about the centre of mass, q the unit quaternion with the sign nearer q0: a rotation by angle
    a moves a point at r by ``2 r sin(a / 2)``, and ``|q - q0| >= sin(a / 2)``), and the centre
    of mass, inside the hull, moved no further than its farthest vertex; only bodies between the
    two are tested exactly, on the vertices of the convex hull of all their parts (a
    displacement's largest coordinate is a convex function of the point, so its maximum over the
    parts' vertices is at one of these).

    A body that moved wakes the sleeping bodies within ``pad`` of it. Rather than asking Bullet
    at every step, each query looks ``_REACH_M`` further and keeps the clearance of the nearest
    sleeper beyond ``pad``: distances change by no more than the body's points move, so until the
    bound above, taken from the pose of that query, exceeds the clearance, no sleeper can have
    come within ``pad``. The sleepers woken, and the steps they are woken at, are those of a
    query at every step.
    """

    _SLACK_M = 1e-7  # covers the rounding of the bounds (Bullet keeps quaternions unit to ~1e-15)
    _REACH_M = 5e-3  # how much further than the pad a neighbour query looks

    def __init__(self, sim: "PackingSim", bodies: list[int]):
        self._sim, self.bodies = sim, []
        self._raw: list[tuple[float, ...]] = []  # centre of mass when the body joined, Bullet's units
        self._quat: list[tuple[float, ...]] = []  # Bullet's quaternion then
        self._two_r: list[float] = []  # twice the hull's radius about the centre of mass, Bullet's units
        self._local: list[np.ndarray] = []  # body-frame vertices of the parts' convex hull
        self._points: list[np.ndarray] = []  # the same in the world when the body joined
        # per body: (centre of mass, quaternion, clearance less the slack) at its last neighbour
        # query, in Bullet's units, or None
        self._query: list[tuple | None] = []
        self.add(bodies)

    def add(self, bodies: list[int]) -> None:
        sim = self._sim
        got, pos = sim._raw_poses(bodies)
        hulls = [sim._extreme(b) for b in bodies]
        self.bodies = self.bodies + list(bodies)
        self._raw += [tuple(g[0]) for g in got]
        self._quat += [tuple(g[1]) for g in got]
        self._two_r += [two_r for _, two_r in hulls]
        self._local += [local for local, _ in hulls]
        self._points += [v @ R.T + x for (v, _), R, x in zip(hulls, matrices_from_quats([g[1] for g in got]), pos)]
        self._query += [None] * len(bodies)

    def reach(self, dist: float, pad: float) -> set[int]:
        """The sleeping bodies within ``pad`` metres of a body with a hull vertex more than ``dist`` from where it was.

        Plain Python floats per body (a handful of bodies: numpy's per-call cost would dominate).
        The bounds are taken in Bullet's units, each with ``_SLACK_M`` to spare; the exact test
        repeats, in metres, the operations that placed the starting vertices (:meth:`add`).
        """
        sim = self._sim
        p, cid, s = sim._p, sim._cid, sim._scale
        get = p.getBasePositionAndOrientation
        over, under = (dist + self._SLACK_M) * s, (dist - self._SLACK_M) * s
        found: set[int] = set()
        for k, body in enumerate(self.bodies):
            xyz, q = get(body, physicsClientId=cid)
            last = self._query[k]
            # no sleeping body can have come within pad since the last query
            if last is not None and _motion_bound(xyz, last[0], q, last[1], self._two_r[k]) <= last[2]:
                continue
            x0, y0, z0 = self._raw[k]
            if max(abs(xyz[0] - x0), abs(xyz[1] - y0), abs(xyz[2] - z0)) <= over:  # else the centre of
                if _motion_bound(xyz, self._raw[k], q, self._quat[k], self._two_r[k]) <= under:  # mass moved
                    continue
                x = np.array([xyz[0] / s, xyz[1] / s, xyz[2] / s])
                pts = self._local[k] @ matrix_from_one_quat(q).T + x
                if float(np.abs(pts - self._points[k]).max()) <= dist:
                    continue
            near, clearance = sim._near(body, pad, self._REACH_M)
            found |= near
            self._query[k] = (xyz, q, (clearance - self._SLACK_M) * s)
        return found


def _motion_bound(x: Sequence[float], x0: Sequence[float], q: Sequence[float], q0: Sequence[float],
                  two_r: float) -> float:
    """Farthest any point within ``two_r / 2`` of the centre of mass can have moved (see :class:`_Watch`).

    ``x0``, ``x``: the centre of mass before and after (in the unit of ``two_r``); ``q0``, ``q``:
    the unit quaternions then, the rotation term using ``|q - q0|`` for the sign of ``q`` nearer
    ``q0``, i.e. ``sqrt(2 - 2 |q . q0|)`` (its rounding, about 1e-8 of ``two_r``, lies well within
    ``_Watch._SLACK_M``).
    """
    dot = abs(q[0] * q0[0] + q[1] * q0[1] + q[2] * q0[2] + q[3] * q0[3])
    return math.dist(x, x0) + two_r * math.sqrt(max(0.0, 2.0 - 2.0 * dot))


@dataclass(frozen=True)
class SettleResult:
    """Outcome of :meth:`PackingSim.settle`.

    Attributes:
        steps: physics steps taken.
        sim_time_s: simulated seconds (steps x time step).
        settled: every checked body came to rest before the cap.
        unstable: the simulation blew up (see ``reason``); positions are then meaningless.
        max_speed: largest linear speed of a checked body at the last check, m/s.
        reason: ``""``, or why it is unstable (``"speed"``, ``"energy"``, ``"nan"``).
        rest_time_s: simulated time of the first check of the final calm streak (when the
            scene came to rest for good); ``sim_time_s`` when it never did.
    """

    steps: int
    sim_time_s: float
    settled: bool
    unstable: bool
    max_speed: float
    reason: str = ""
    rest_time_s: float = 0.0


@dataclass(frozen=True, eq=False)
class ObjectState:
    """Where an object is.

    ``transform`` (4, 4) of its mesh frame in the world (metres); ``position`` (3,) its centre of
    mass; ``quaternion`` (4,) ``(x, y, z, w)`` of that frame.
    """

    name: str
    body: int
    position: np.ndarray
    quaternion: np.ndarray
    transform: np.ndarray


@dataclass
class _Body:
    name: str
    shape: CollisionShape
    dynamic: bool


#: The heightmap's cover (SimConfig.heightmap = "cover", :meth:`PackingSim._covered`): cells are
#: shrunk by _COVER_EDGE_M before the objects' surfaces are rasterised into them, so a surface
#: reaching less than that into a cell does not claim it (a centre ray lets an object's edge reach
#: up to half a cell, 5 mm, into a neighbouring cell unseen; the cover, 2 mm) while every wall of
#: 4 mm or more meets a shrunk cell; a cell is raised where the cover is over _COVER_RISE_M above
#: its centre ray; an object is re-rasterised once one of its hull vertices moved _COVER_MOVE_M.
_COVER_EDGE_M = 2e-3
_COVER_RISE_M = 1e-3
_COVER_MOVE_M = 5e-4
#: A centre ray that last hit more than this above an object's highest hull vertex hit another
#: object (the collision margin, 0.1 mm, is the furthest a surface reaches beyond the vertices).
_HIDDEN_M = 1e-3
#: How far beyond an object's AABB its cells are taken: the rescan's cells around it, and the
#: cells its exact rays are computed over (so a full and an incremental map agree).
_CELL_PAD_M = 1e-3


class PackingSim:
    """One PyBullet DIRECT world holding a container and the objects packed into it.

    Args:
        container: bin size in metres.
        cfg: physics settings; ``cfg.mode`` selects full / partial / kinematic simulation.
        walls: build the four walls (False: a bare floor, as for pose verification).
    """

    def __init__(self, container: Container = Container(), cfg: SimConfig = SimConfig(), walls: bool = True):
        self._cid = -1
        self.container, self.cfg, self._scale = container, cfg, float(cfg.world_scale)
        self._p = p = import_pybullet()
        self._cid = p.connect(p.DIRECT)
        if self._cid < 0:
            raise RuntimeError("PackingSim: cannot open a PyBullet DIRECT client")
        self._shapes: dict[str, CollisionShape] = {}
        self._bodies: dict[int, _Body] = {}
        self._scanned: dict[int, tuple[tuple, np.ndarray]] = {}  # poses of the last heightmap scan
        self._seen: dict[int, tuple[tuple, np.ndarray]] = {}  # last computed hull vertices (see _poses)
        self._boxes: dict[int, tuple[tuple, np.ndarray, np.ndarray]] = {}  # their AABBs (see _aabbs)
        self._tops: dict[int, tuple] = {}  # per object: (raw pose, dh, i0, j0, exact ray tops); see _exact
        # per object: (hull vertices when rasterised, dh, i0, j0, highest-surface block); see _covered
        self._cover: dict[int, tuple[np.ndarray, float, int, int, np.ndarray]] = {}
        self._asleep: set[int] = set()  # dynamic bodies made static between settles (cfg.sleep)
        self._pending: set[int] = set()  # asleep bodies to wake at the next settle (a neighbour left)
        self._walls = walls
        self._extremes: dict[str, tuple[np.ndarray, float]] = {}  # see _extreme
        self._rays: tuple[float, list, list] | None = None  # see _ray_ends
        self._live: set[str] = set()  # cached shapes that exist in the current world
        self._static = self._build_world()

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Disconnect the client (idempotent)."""
        if self._cid >= 0:
            try:
                self._p.disconnect(physicsClientId=self._cid)
            finally:
                self._cid = -1

    def __enter__(self) -> "PackingSim":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    def reset(self) -> None:
        """Start from an empty bin: a new PyBullet world with the same container and settings.

        A new world rather than removing the bodies one by one: Bullet's broadphase and its
        arrays keep the order of what happened before, and with sleeping bodies (``cfg.sleep``)
        that history changes later contacts in the last digits, so an episode would depend on
        the episodes played before it in this world. Cached shapes are re-created from their
        parts when next used. The empty bin's all-zero map becomes the reference of
        :meth:`rescan`.
        """
        self._p.resetSimulation(physicsClientId=self._cid)
        self._bodies, self._live = {}, set()
        self._asleep, self._pending = set(), set()
        self._scanned, self._cover, self._seen, self._boxes, self._tops = {}, {}, {}, {}, {}
        self._static = self._build_world()

    # ------------------------------------------------------------------ scene
    def _build_world(self) -> list[int]:
        """Gravity, engine settings and the container of an empty world; the container's body ids."""
        p, cid, cfg = self._p, self._cid, self.cfg
        p.setGravity(0, 0, -_GRAVITY * self._scale, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=cfg.time_step_s,
            numSolverIterations=cfg.solver_iterations,
            contactERP=cfg.contact_erp,
            deterministicOverlappingPairs=1,
            enableConeFriction=int(cfg.cone_friction),
            physicsClientId=cid,
        )
        return self._build_container(self._walls)

    def _build_container(self, walls: bool) -> list[int]:
        p, cid, s = self._p, self._cid, self._scale
        sx, sy, sz = self.container.size
        t, h = 0.05, sz + 0.1  # wall thickness and height (taller than the bin), metres
        boxes = [((sx / 2, sy / 2, -t / 2), (1.5 * sx + t, 1.5 * sy + t, t / 2))]  # floor beyond the walls
        if walls:
            boxes += [
                ((-t / 2, sy / 2, h / 2), (t / 2, sy / 2 + t, h / 2)),
                ((sx + t / 2, sy / 2, h / 2), (t / 2, sy / 2 + t, h / 2)),
                ((sx / 2, -t / 2, h / 2), (sx / 2 + t, t / 2, h / 2)),
                ((sx / 2, sy + t / 2, h / 2), (sx / 2 + t, t / 2, h / 2)),
            ]
        ids = []
        for centre, half in boxes:
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[e * s for e in half], physicsClientId=cid)
            body = p.createMultiBody(0, shape, basePosition=[c * s for c in centre], physicsClientId=cid)
            p.changeDynamics(body, -1, lateralFriction=self.cfg.friction, restitution=self.cfg.restitution,
                             frictionAnchor=int(self.cfg.friction_anchor), physicsClientId=cid)
            grey = 0.55 if not ids else 0.8  # floor darker than the walls
            p.changeVisualShape(body, -1, rgbaColor=[grey, grey, grey + 0.03, 1.0], physicsClientId=cid)
            ids.append(body)
        return ids

    def preload(self, name: str, parts, volume: float) -> None:
        """Build (and cache) an object's collision shape now rather than at its first drop."""
        self._shape(name, parts, volume)

    def _shape(self, name: str, parts, volume: float) -> CollisionShape:
        """The cached collision shape of ``name``, built on first use."""
        if name not in self._shapes:
            self._shapes[name] = build_shape(self._p, self._cid, parts, volume, self.cfg.density_kg_m3,
                                             self._scale, name, self.cfg.merge_parts,
                                             planes=self.cfg.rays == "exact", cache_dir=cache_root() / "shapes")
        elif name not in self._live:  # built in an earlier world (see reset): load its parts again
            shape = self._shapes[name]
            self._shapes[name] = dataclasses.replace(shape, shape_id=load_shape(
                self._p, self._cid, shape.obj_text, self._scale, name, cache_root() / "shapes"))
        self._live.add(name)
        return self._shapes[name]

    def add_object(
        self,
        parts: Sequence[Part] | str | os.PathLike,
        volume: float,
        transform_world: np.ndarray,
        name: str,
        clearance_m: float | None = None,
    ) -> int:
        """Put an object into the world.

        Args:
            parts: convex parts ``[(vertices (n, 3), faces (m, 3)), ...]`` in the object's mesh
                frame (metres, centre of mass at the origin), or a parts OBJ file with one ``o``
                group per hull. Ignored after the first call for ``name`` (shapes are cached).
            volume: object volume, m^3; mass = ``cfg.density_kg_m3 * volume``.
            transform_world: (4, 4) pose of the mesh frame in the world, metres.
            name: object id; bodies of one name share one collision shape.
            clearance_m: lift above ``transform_world`` at release; None means
                ``cfg.release_clearance_m`` in full/partial mode and 0 in kinematic mode.

        Returns:
            The body id (use it with :meth:`settle`, :meth:`remove_object`, ...).
        """
        shape = self._shape(name, parts, volume)
        T = np.asarray(transform_world, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"PackingSim.add_object({name!r}): transform_world must be a finite 4x4 matrix")
        dynamic = self.cfg.mode != "kinematic"
        if clearance_m is None:
            clearance_m = self.cfg.release_clearance_m if dynamic else 0.0
        pos = T[:3, 3] + np.array([0.0, 0.0, clearance_m])
        quat = quat_from_matrix(T[:3, :3] @ shape.rot)
        p, cid = self._p, self._cid
        body = p.createMultiBody(
            shape.mass if dynamic else 0.0, shape.shape_id, basePosition=(pos * self._scale).tolist(),
            baseOrientation=quat.tolist(), useMaximalCoordinates=True, physicsClientId=cid,
        )
        kw = dict(lateralFriction=self.cfg.friction, restitution=self.cfg.restitution,
                  frictionAnchor=int(self.cfg.friction_anchor),
                  collisionMargin=self.cfg.collision_margin_m * self._scale, physicsClientId=cid)
        if dynamic:  # the mass must come along: an inertia alone resets a rigid body's mass to 0
            kw.update(mass=shape.mass, localInertiaDiagonal=(shape.inertia * self._scale**2).tolist())
        p.changeDynamics(body, -1, **kw)
        p.changeVisualShape(body, -1, rgbaColor=colour(name), physicsClientId=cid)
        self._bodies[body] = _Body(name, shape, dynamic)
        self._forget(body)  # body ids are reused after removals
        return body

    def remove_object(self, body: int) -> None:
        """Delete a body from the world (its cached shape stays)."""
        if body not in self._bodies:
            raise KeyError(f"PackingSim.remove_object: no object with body id {body}")
        if self._asleep:  # what rested on or against it must move at the next settle
            self._pending |= self._neighbours(body)
        self._p.removeBody(body, physicsClientId=self._cid)
        del self._bodies[body]
        self._forget(body)
        self._asleep.discard(body)
        self._pending.discard(body)

    def _forget(self, body: int) -> None:
        """Drop what is cached of a body id's geometry (vertices, AABB, exact ray tops)."""
        for cache in (self._seen, self._boxes, self._tops):
            cache.pop(body, None)

    def freeze(self, body: int) -> None:
        """Make a body static (mass 0): it never moves again (partial simulation)."""
        if self._bodies[body].dynamic:
            self._make_static(body)
            self._bodies[body].dynamic = False

    def _make_static(self, body: int, **dynamics) -> None:
        """Mass 0 at rest, in Bullet's static collision group (``dynamics``: more changeDynamics)."""
        p, cid = self._p, self._cid
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=cid)
        p.changeDynamics(body, -1, mass=0.0, physicsClientId=cid, **dynamics)
        # Mass 0 alone keeps the body in the dynamic broadphase group, so static pairs would
        # still be collided every step (and their stale manifolds reported): regroup it.
        p.setCollisionFilterGroupMask(body, -1, _STATIC_GROUP, _STATIC_MASK, physicsClientId=cid)

    def _sleeping(self) -> bool:
        return self.cfg.sleep and self.cfg.mode == "full"

    def _sleep(self, body: int) -> None:
        """Put a resting dynamic body to sleep: static (as :meth:`freeze`) until woken."""
        self._make_static(body, activationState=self._p.ACTIVATION_STATE_SLEEP)
        self._asleep.add(body)

    def _wake(self, body: int) -> None:
        """Make a sleeping body dynamic again, at rest where it lies."""
        p, cid, shape = self._p, self._cid, self._bodies[body].shape
        p.changeDynamics(body, -1, mass=shape.mass, localInertiaDiagonal=(shape.inertia * self._scale**2).tolist(),
                         activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=cid)
        p.setCollisionFilterGroupMask(body, -1, _DYNAMIC_GROUP, _DYNAMIC_MASK, physicsClientId=cid)
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=cid)
        self._asleep.discard(body)

    def _in_order(self, bodies: set[int]) -> list[int]:
        """``bodies`` in insertion order (body ids are reused in another order after removals)."""
        return [b for b in self._bodies if b in bodies]

    def _neighbours(self, body: int) -> set[int]:
        """Sleeping bodies whose collision shape comes within ``cfg.wake_pad_m`` of ``body``'s."""
        return self._near(body, self.cfg.wake_pad_m, 0.0)[0]

    def _near(self, body: int, pad: float, reach: float) -> tuple[set[int], float]:
        """Sleeping bodies within ``pad`` metres of ``body``, and the clearance of the others.

        Looks ``reach`` metres further: the clearance (at most ``reach``) is how far beyond
        ``pad`` the nearest other sleeping body lies. A sleeping body is within ``pad`` when
        Bullet reports a closest point at that distance or less, as a query at ``pad`` would.
        """
        p, cid, s = self._p, self._cid, self._scale
        pad_s, look = pad * s, (pad + reach) * s
        lo, hi = p.getAABB(body, -1, physicsClientId=cid)
        hits = p.getOverlappingObjects([v - look for v in lo], [v + look for v in hi], physicsClientId=cid) or ()
        near, clearance = set(), reach
        for b in {b for b, _ in hits if b in self._asleep and b != body}:
            points = p.getClosestPoints(body, b, look, physicsClientId=cid)
            if points:
                d = min(c[8] for c in points)
                if d <= pad_s:
                    near.add(b)
                else:
                    clearance = min(clearance, (d - pad_s) / s)
        return near, clearance

    @property
    def sleeping(self) -> list[int]:
        """Body ids of the objects asleep now (``cfg.sleep``), in insertion order."""
        return self._in_order(self._asleep)

    @property
    def bodies(self) -> list[int]:
        """Body ids of the objects, in insertion order."""
        return list(self._bodies)

    # ------------------------------------------------------------------ dynamics
    def step(self, n: int = 1) -> None:
        """Advance the world by ``n`` fixed time steps."""
        for _ in range(n):
            self._p.stepSimulation(physicsClientId=self._cid)

    def settle(self, new_body: int | None = None) -> SettleResult:
        """Simulate until the scene is at rest (see the module docstring for the rule).

        Args:
            new_body: the body just released. In partial mode only it is simulated and it is
                frozen afterwards; its mass sets the energy floor of the instability test.

        Returns:
            A :class:`SettleResult`; kinematic mode returns at once with zero steps.
        """
        cfg = self.cfg
        if cfg.mode == "kinematic":
            return SettleResult(0, 0.0, True, False, 0.0)
        dyn = [b for b, o in self._bodies.items() if o.dynamic]
        watch = [new_body] if cfg.mode == "partial" and new_body in dyn else dyn
        if self._sleeping():
            woken = set(self._pending)
            if new_body in self._bodies:
                woken |= self._neighbours(new_body)
            for b in self._in_order(woken):
                self._wake(b)
            self._pending = set()
            watch = [b for b in dyn if b not in self._asleep]
        if not watch:
            return SettleResult(0, 0.0, True, False, 0.0)
        try:
            return self._settle(watch, new_body)
        finally:
            if cfg.mode == "partial":
                for body in watch:
                    self.freeze(body)
            elif self._sleeping():  # _settle appended every body it woke
                lin, ang = self._kinematics(watch)[2:]
                calm = ((np.linalg.norm(lin, axis=1) <= cfg.sleep_speed) &
                        (np.linalg.norm(ang, axis=1) <= cfg.sleep_spin))
                for body, still in zip(watch, calm):
                    if still:  # a body still creeping stays awake, simulated and watched
                        self._sleep(body)

    def _settle(self, watch: list[int], new_body: int | None) -> SettleResult:
        """The settle loop of :meth:`settle`; with ``cfg.sleep`` it appends the bodies it wakes to ``watch``."""
        cfg = self.cfg
        mass = np.array([self._bodies[b].shape.mass for b in watch])
        moments = np.array([self._bodies[b].shape.inertia for b in watch])
        m_new = self._bodies[new_body].shape.mass if new_body in self._bodies else float(mass.min())
        energy_floor = m_new * _GRAVITY * 0.005  # a 5 mm drop: sub-millimetre jitter stays below it
        dt = cfg.time_step_s
        max_steps = max(1, int(math.ceil(cfg.max_sim_time_s / dt - 1e-9)))
        min_steps = int(math.ceil(cfg.min_sim_time_s / dt - 1e-9))
        steps, calm, calm_since, vmax = 0, 0, 0, 0.0
        sleeping = self._sleeping()
        origin = _Watch(self, watch) if sleeping else None
        z0 = self._kinematics(watch, velocities=False)[0][:, 2]
        while steps < max_steps:
            n = min(cfg.check_every, max_steps - steps)
            if sleeping:  # a body that moved wakes the sleeping ones beside it, at once
                for _ in range(n):
                    self.step(1)
                    near = origin.reach(cfg.wake_move_m, cfg.wake_pad_m)
                    if near:
                        woken = self._in_order(near)
                        for b in woken:
                            self._wake(b)
                        watch += woken
                        mass = np.append(mass, [self._bodies[b].shape.mass for b in woken])
                        moments = np.vstack([moments, [self._bodies[b].shape.inertia for b in woken]])
                        origin.add(woken)
                        z0 = np.append(z0, self._kinematics(woken, velocities=False)[0][:, 2])
                        calm = -1  # the woken bodies have barely been simulated: this check does not count
            else:
                self.step(n)
            steps += n
            pos, rot, lin, ang = self._kinematics(watch)
            if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(lin)) and np.all(np.isfinite(ang))):
                return SettleResult(steps, steps * dt, False, True, math.inf, "nan", steps * dt)
            v = np.linalg.norm(lin, axis=1)
            w = np.linalg.norm(ang, axis=1)
            vmax = float(v.max())
            if vmax > cfg.unstable_speed:
                return SettleResult(steps, steps * dt, False, True, vmax, "speed", steps * dt)
            w_body = np.einsum("nji,nj->ni", rot, ang)  # angular velocity in the principal frame
            kinetic = 0.5 * float(mass @ v**2 + np.sum(moments * w_body**2))
            released = max(0.0, float(mass @ (z0 - pos[:, 2])) * _GRAVITY)
            if kinetic > cfg.unstable_energy_factor * (released + energy_floor):
                return SettleResult(steps, steps * dt, False, True, vmax, "energy", steps * dt)
            quiet = vmax < cfg.linear_speed_tol and float(w.max()) < cfg.angular_speed_tol
            calm = calm + 1 if quiet and calm >= 0 else 0
            calm_since = steps if calm == 1 else calm_since
            if calm >= cfg.rest_checks and steps >= min_steps:
                return SettleResult(steps, steps * dt, True, False, vmax, "", calm_since * dt)
        at_rest = calm >= cfg.rest_checks
        return SettleResult(steps, steps * dt, at_rest, False, vmax, "", (calm_since if calm else steps) * dt)

    def _extreme(self, body: int) -> tuple[np.ndarray, float]:
        """The body-frame vertices of the convex hull of all its parts, and twice their reach (cached per shape).

        The reach is the farthest vertex from the centre of mass plus the collision margin (the
        collision surface lies up to the margin beyond the vertices), in Bullet's units.
        """
        name = self._bodies[body].name
        if name not in self._extremes:
            shape = self._bodies[body].shape
            local = shape.points[shape.hull]
            two_r = 2.0 * self._scale * (float(np.linalg.norm(local, axis=1).max()) + self.cfg.collision_margin_m)
            self._extremes[name] = (local, two_r)
        return self._extremes[name]

    def _raw_poses(self, bodies: Sequence[int]) -> tuple[list, np.ndarray]:
        """Bullet's ``(position, quaternion)`` of each body as returned, and the centres of mass (n, 3) in metres."""
        p, cid = self._p, self._cid
        got = [p.getBasePositionAndOrientation(b, physicsClientId=cid) for b in bodies]
        return got, np.array([g[0] for g in got]).reshape(-1, 3) / self._scale

    def _kinematics(self, bodies: Sequence[int], velocities: bool = True) -> tuple[np.ndarray, ...]:
        """Body-frame poses and velocities in real units.

        pos (n,3) m, rot (n,3,3), lin (n,3) m/s, ang (n,3) rad/s (zeros with ``velocities=False``).
        """
        p, cid = self._p, self._cid
        got, pos = self._raw_poses(bodies)
        vel = [p.getBaseVelocity(b, physicsClientId=cid) if velocities else ((0.0,) * 3, (0.0,) * 3) for b in bodies]
        lin = np.array([v for v, _ in vel]).reshape(-1, 3) / self._scale
        return pos, matrices_from_quats([g[1] for g in got]), lin, np.array([w for _, w in vel]).reshape(-1, 3)

    # ------------------------------------------------------------------ queries
    def object_transform(self, body: int) -> np.ndarray:
        """(4, 4) pose of the body's mesh frame in the world, metres."""
        pos, rot = self._kinematics([body])[:2]
        T = np.eye(4)
        T[:3, :3] = rot[0] @ self._bodies[body].shape.rot.T
        T[:3, 3] = pos[0]
        return T

    def object_states(self) -> list[ObjectState]:
        """Every object's name, body id, centre of mass and mesh-frame pose (metres)."""
        states = []
        for body, b in self._bodies.items():
            T = self.object_transform(body)
            states.append(ObjectState(b.name, body, T[:3, 3].copy(), quat_from_matrix(T[:3, :3]), T))
        return states

    def velocities(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """Linear (3,) m/s and angular (3,) rad/s velocity of a body's centre of mass."""
        _, _, lin, ang = self._kinematics([body])
        return lin[0], ang[0]

    def aabb(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """Exact world AABB ``(lo (3,), hi (3,))`` of a body's hull vertices, metres."""
        lo, hi = self._aabbs([body])[0]
        return lo.copy(), hi.copy()

    def out_of_bounds(self, container: Container | None = None, tol: float | None = None) -> list[int]:
        """Bodies whose AABB leaves the bin by more than ``tol`` metres (sides, floor, or top).

        Args:
            container: the bin to test against (default: this world's).
            tol: tolerance in metres (the environment's ``bounds_tol_m``; default 0).
        """
        c = container or self.container
        tol = 0.0 if tol is None else tol
        lo_ok, hi_ok = np.full(3, -tol), np.array(c.size) + tol
        bodies = list(self._bodies)
        if not bodies:
            return []
        boxes = self._aabbs(bodies)
        lo, hi = np.array([b[0] for b in boxes]), np.array([b[1] for b in boxes])
        out = np.any(lo < lo_ok, axis=1) | np.any(hi > hi_ok, axis=1)
        return [b for b, o in zip(bodies, out.tolist()) if o]

    def _aabbs(self, bodies: Sequence[int]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Exact world AABBs of several bodies, with one pose query per body."""
        poses, boxes = self._poses(bodies), self._boxes
        for b in bodies:
            raw, pts = poses[b]
            if b not in boxes or boxes[b][0] is not raw:  # the box of these very vertices is kept
                boxes[b] = (raw, pts.min(axis=0), pts.max(axis=0))
        return [boxes[b][1:] for b in bodies]

    def max_penetration(self) -> float:
        """Deepest contact penetration between any two shapes right now, metres (>= 0)."""
        contacts = self._p.getContactPoints(physicsClientId=self._cid)
        return max([0.0] + [-c[8] / self._scale for c in contacts])

    def cell_rect(self, body: int, dh: float, pad_m: float = _CELL_PAD_M) -> tuple[int, int, int, int]:
        """Heightmap cells ``(i0, i1, j0, j1)`` under a body's AABB grown by ``pad_m`` metres.

        Half-open, clipped to the bin: the only cells whose rays the body can intercept.
        """
        return self._rect(*self.aabb(body), dh, pad_m)

    def _rect(self, lo: np.ndarray, hi: np.ndarray, dh: float, pad_m: float = _CELL_PAD_M,
              centres: bool = True) -> tuple[int, int, int, int]:
        """Cells whose centre (``centres``; else any of whose area) lies in the AABB grown by ``pad_m``."""
        nx, ny = self.container.grid_shape(dh)
        half = 0.5 if centres else 0.0
        i0, j0 = (max(0, math.ceil((v - pad_m) / dh - half) - (0 if centres else 1)) for v in lo[:2])
        i1, j1 = (math.floor((v + pad_m) / dh - half) + 1 for v in hi[:2])
        i1, j1 = min(nx, i1), min(ny, j1)
        return i0, max(i0, i1), j0, max(j0, j1)

    def heightmap(self, dh: float, rect: tuple[int, int, int, int] | None = None,
                  base: np.ndarray | None = None) -> np.ndarray:
        """Container heightmap from top-down ray casts through the cell centres.

        Args:
            dh: cell size, metres.
            rect: ``(i0, i1, j0, j1)`` half-open cell block to rescan (e.g. from
                :meth:`cell_rect`); other cells are copied from ``base``. None: the whole bin
                (which also makes the current poses the reference of :meth:`rescan`).
            base: (nx, ny) previous heightmap (required with ``rect``; not modified).

        Returns:
            (nx, ny) float32, metres above the floor; 0 where a ray reaches the floor.
        """
        nx, ny = self.container.grid_shape(dh)
        if rect is None:
            self._scanned = self._poses()
            return self._covered(self._cast(np.ones((nx, ny), bool), np.zeros((nx, ny), np.float32), dh,
                                            self._scanned), dh, self._scanned)
        if base is None or np.shape(base) != (nx, ny):
            raise ValueError(f"PackingSim.heightmap: rect needs a base map of shape {(nx, ny)}")
        i0, i1, j0, j1 = rect
        cells = np.zeros((nx, ny), bool)
        cells[i0:i1, j0:j1] = True
        return self._covered(self._cast(cells, np.array(base, dtype=np.float32), dh), dh)

    def rescan(self, dh: float, base: np.ndarray, moved_tol_m: float = 0.0,
               full_fraction: float = 0.5) -> tuple[np.ndarray, int]:
        """The heightmap after objects were added, removed or moved, re-casting only where needed.

        Only the cells an object left or entered since the last scan are re-cast.

        The reference poses are those of the previous :meth:`rescan` or full :meth:`heightmap`
        of this world, and ``base`` must be the map it returned. An object counts as moved when
        its pose changed and some hull vertex moved more than ``moved_tol_m`` (0: any change);
        the cells under its AABB before and after (grown by 1 mm) are re-cast, and it becomes
        the reference. Cells no moved object covers see only unchanged geometry, so with
        ``moved_tol_m`` = 0 the result equals a full rescan exactly; with a tolerance, each
        object is seen at a pose within that distance of its true one.

        Args:
            dh: cell size, metres.
            base: (nx, ny) map of the previous scan (not modified).
            moved_tol_m: vertex displacement (metres) below which an object is not re-cast.
            full_fraction: re-cast the whole bin when more than this fraction of its cells is
                due (one batch is cheaper than many masked cells).

        Returns:
            ``(heightmap (nx, ny) float32 metres, number of cells re-cast)``.
        """
        nx, ny = self.container.grid_shape(dh)
        if np.shape(base) != (nx, ny):
            raise ValueError(f"PackingSim.rescan: base must have shape {(nx, ny)}, got {np.shape(base)}")
        base = np.asarray(base)
        now = self._poses()
        cells = np.zeros((nx, ny), bool)
        moved = set()

        rays = self.cfg.heightmap == "rays"

        def mark(pts):  # the cover reads a cell's whole area, the rays its centre
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            i0, i1, j0, j1 = self._rect(lo, hi, dh, centres=rays)
            if rays:  # a ray that last hit above the object's top hit something else, still there
                cells[i0:i1, j0:j1] |= base[i0:i1, j0:j1] <= hi[2] + _HIDDEN_M
            else:
                cells[i0:i1, j0:j1] = True

        for b, (pose, pts) in now.items():
            ref = self._scanned.get(b)
            if ref is not None and (ref[0] == pose or (moved_tol_m > 0
                                                       and float(np.abs(pts - ref[1]).max()) <= moved_tol_m)):
                continue
            moved.add(b)
            mark(pts)
            if ref is not None:
                mark(ref[1])
        for b, (_, pts) in self._scanned.items():
            if b not in now:  # removed since the last scan
                mark(pts)
        if cells.mean() > full_fraction:
            return self.heightmap(dh), nx * ny
        self._scanned = {b: now[b] if b in moved else self._scanned[b] for b in now}
        return self._covered(self._cast(cells, np.array(base, dtype=np.float32), dh, now), dh, now), int(cells.sum())

    def _covered(self, rays: np.ndarray, dh: float, now: dict | None = None) -> np.ndarray:
        """``rays`` raised to the objects' highest collision surface where a centre ray missed it.

        With ``cfg.heightmap == "cover"``, each object's hull triangles are rasterised at its pose
        (:func:`packbench.env.heightmap.surface_top`, cells shrunk by ``_COVER_EDGE_M``) and a
        cell takes that height wherever it is more than ``_COVER_RISE_M`` above the ray's. An
        object is re-rasterised only after a hull vertex moved ``_COVER_MOVE_M`` from where it
        was rasterised (settled piles creep by micrometres at every placement). A cell whose
        ray saw within 1 mm of the highest surface over it keeps its ray height exactly.
        Returns ``rays`` itself (modified) or it unchanged.
        """
        if self.cfg.heightmap != "cover" or not self._bodies:
            self._cover = {}
            return rays
        from packbench.env.heightmap import surface_top

        now = self._poses() if now is None else now
        cover = np.full(rays.shape, -np.inf, np.float32)
        for b, (_, pts) in now.items():
            c = self._cover.get(b)
            if c is None or c[1] != dh or float(np.abs(pts - c[0]).max()) > _COVER_MOVE_M:
                tri = pts[self._bodies[b].shape.faces]
                c = (pts, dh, *surface_top(tri, dh, rays.shape, _COVER_EDGE_M))
                self._cover[b] = c
            _, _, i0, j0, top = c
            if top.size:
                block = cover[i0:i0 + top.shape[0], j0:j0 + top.shape[1]]
                np.maximum(block, top, out=block)
        self._cover = {b: c for b, c in self._cover.items() if b in now}
        rise = cover > rays + _COVER_RISE_M
        rays[rise] = cover[rise]
        return rays

    def _poses(self, bodies: Sequence[int] | None = None) -> dict[int, tuple[tuple, np.ndarray]]:
        """Objects' raw poses (Bullet's position + quaternion) and world hull vertices (metres).

        Every object, or those of ``bodies``. The vertices of a body whose raw pose is the one
        they were last computed for are reused (a resting pile's are the same placement after
        placement), the same numbers as computing them again.
        """
        p, cid, s = self._p, self._cid, self._scale
        bodies = list(self._bodies) if bodies is None else list(bodies)
        raw = [p.getBasePositionAndOrientation(b, physicsClientId=cid) for b in bodies]
        seen = self._seen
        todo = [k for k, b in enumerate(bodies) if b not in seen or seen[b][0] != raw[k]]
        if todo:
            rot = matrix_from_quat(np.array([raw[k][1] for k in todo]))
            pos = np.array([raw[k][0] for k in todo]) / s
            for n, k in enumerate(todo):
                seen[bodies[k]] = (raw[k], self._bodies[bodies[k]].shape.points @ rot[n].T + pos[n])
        return {b: seen[b] for b in bodies}

    def _cast(self, cells: np.ndarray, out: np.ndarray, dh: float, now: dict | None = None) -> np.ndarray:
        """Ray-cast the cells where ``cells`` (nx, ny) is True into ``out`` (modified, returned).

        ``now``: the objects' :meth:`_poses`, if the caller has them (exact rays).
        """
        flat = np.flatnonzero(cells)
        if len(flat) == 0:
            return out
        if self.cfg.rays == "exact":
            out[cells] = self._exact(dh, cells.shape, now)[cells]
            return out
        src, dst = self._ray_ends(dh, cells.shape)
        heights = np.zeros(len(flat))
        p, cid, floor = self._p, self._cid, self._static[0]
        for k in range(0, len(flat), _RAY_CHUNK):
            chunk = flat[k:k + _RAY_CHUNK].tolist()
            hits = p.rayTestBatch([src[c] for c in chunk], [dst[c] for c in chunk], numThreads=1,
                                  physicsClientId=cid)
            if len(hits) != len(chunk):
                raise RuntimeError(f"PackingSim.heightmap: PyBullet answered {len(hits)} of {len(chunk)} "
                                   "rays")
            heights[k:k + len(chunk)] = [h[3][2] if h[0] not in (-1, floor) else 0.0 for h in hits]
        out[np.divmod(flat, cells.shape[1])] = np.maximum(heights / self._scale, 0.0)
        return out

    def _exact(self, dh: float, shape: tuple[int, int], now: dict | None = None) -> np.ndarray:
        """The whole map from exact rays (``cfg.rays == "exact"``, :func:`packbench.env.rays.ray_tops_many`).

        Each object's tops over the cells near its parts are kept and recomputed only when
        its raw pose changed (those of all such objects in one batch); a cell reads the highest
        of them, and 0 where no object is over it (the floor), as Bullet's rays do. ``now``:
        the objects' :meth:`_poses`, if the caller has them.
        """
        from packbench.env.rays import ray_tops_many

        heights, tops = np.zeros(shape), self._tops
        now = self._poses() if now is None else now
        todo = [b for b, (raw, _) in now.items() if (got := tops.get(b)) is None or got[0] != raw or got[1] != dh]
        if todo:
            posed = [(self._bodies[b].shape.planes, matrix_from_one_quat(now[b][0][1]),
                      np.asarray(now[b][0][0]) / self._scale) for b in todo]
            for b, block in zip(todo, ray_tops_many(posed, self.cfg.collision_margin_m, dh, shape, _CELL_PAD_M,
                                                    self.cfg.ray_radius_m)):
                tops[b] = (now[b][0], dh, *block)
        for b in now:
            _, _, i0, j0, block = tops[b]
            if block.size:
                view = heights[i0:i0 + block.shape[0], j0:j0 + block.shape[1]]
                np.maximum(view, block, out=view)
        return heights

    def _ray_ends(self, dh: float, shape: tuple[int, int]) -> tuple[list, list]:
        """Start and end points (Bullet units) of the vertical ray through each cell centre, row-major."""
        if self._rays is None or self._rays[0] != dh:
            ii, jj = np.indices(shape).reshape(2, -1)
            xy = np.stack([(ii + 0.5) * dh, (jj + 0.5) * dh], axis=1) * self._scale
            top, bottom = (2.0 * self.container.sz + 1.0) * self._scale, -0.01 * self._scale
            self._rays = (dh, np.column_stack([xy, np.full(len(xy), top)]).tolist(),
                          np.column_stack([xy, np.full(len(xy), bottom)]).tolist())
        return self._rays[1], self._rays[2]

    def render(self, width: int = 320, height: int = 240) -> np.ndarray:
        """Headless RGB image (TinyRenderer) of the bin, looking down from above its front wall.

        Returns:
            (height, width, 3) uint8.
        """
        p, s = self._p, self._scale
        sx, sy, sz = self.container.size
        # Far and narrow (little perspective), 72 degrees down: most of the floor shows over the
        # front wall, which is 10 cm taller than the 30 cm deep bin.
        view = p.computeViewMatrixFromYawPitchRoll([sx / 2 * s, sy / 2 * s, 0.0], 6.0 * max(sx, sy, sz) * s,
                                                   0.0, -72.0, 0.0, 2)
        proj = p.computeProjectionMatrixFOV(22.0, width / height, 0.01 * s, 10.0 * s)
        rgba = p.getCameraImage(int(width), int(height), view, proj, renderer=p.ER_TINY_RENDERER,
                                physicsClientId=self._cid)[2]
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()
