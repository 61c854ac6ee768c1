"""Frozen configuration dataclasses, with dict/YAML round trips and a stable hash.

Library functions take one of these; the CLI and the YAML recipes in ``recipes/`` only build
them (a recipe lists deviations from the defaults below). Each field documents its unit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from packbench._io import canonical_json
from packbench._modes import SIM_MODES, SimMode
from packbench.types import Container

__all__ = [
    "StableConfig",
    "VerifyConfig",
    "DedupConfig",
    "DecomposeConfig",
    "WatertightConfig",
    "CutConfig",
    "BlockoutConfig",
    "ScaleConfig",
    "ScaleMode",
    "SourceConfig",
    "PrepareConfig",
    "SimConfig",
    "ShapeSplitConfig",
    "SHAPE_SUBSETS",
    "EnvConfig",
    "SimMode",
    "SIM_MODES",
    "FalloutRule",
    "FALLOUT_RULES",
    "OBJECT_MAP_GEOMETRY",
    "HEIGHTMAP_READS",
    "RAY_CASTS",
    "ACTION_SPACES",
    "ActionSpace",
    "ENV_BEFORE_FIELD",
    "RangeChecked",
    "bounded",
    "literal_choices",
    "to_dict",
    "from_dict",
    "config_hash",
    "with_overrides",
    "checked_env",
    "deep_merge",
    "flatten",
    "load_yaml",
    "ConfigError",
]


class ConfigError(ValueError):
    """A configuration value or recipe key is invalid."""


def bounded(default: Any, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False) -> Any:
    """A dataclass field whose value :class:`RangeChecked` range-checks on construction.

    ``lo`` / ``hi`` bound the value (``lo`` exclusive with ``lo_open``). A mode string needs no
    such field: annotated with a ``Literal``, it is checked against the ``Literal``'s values.
    """
    return field(default=default, metadata={"lo": lo, "hi": hi, "lo_open": lo_open})


_CHOICES: dict[type, dict[str, tuple]] = {}


def literal_choices(cls: type) -> dict[str, tuple]:
    """``{field: allowed values}`` for the fields of dataclass ``cls`` annotated with a ``Literal``.

    ``X | None`` of a ``Literal`` allows None as well. Cached per class.
    """
    if cls not in _CHOICES:
        out = {}
        for name, hint in typing.get_type_hints(cls).items():
            args = typing.get_args(hint)
            if typing.get_origin(hint) is Literal:
                out[name] = args
            elif type(None) in args and any(typing.get_origin(a) is Literal for a in args):
                values = (v for a in args if typing.get_origin(a) is Literal for v in typing.get_args(a))
                out[name] = (*values, None)
        _CHOICES[cls] = out
    return _CHOICES[cls]


class RangeChecked:
    """Mixin: every ``Literal`` field and every field declared with :func:`bounded` is checked on construction.

    An impossible value (``dg=0``, ``buffer_size=-2``, ``mode="fulll"``) is thus refused where it
    enters, whether from the CLI, a recipe or Python, instead of producing a meaningless number
    later; this is the one place a mode is validated.
    """

    def __post_init__(self) -> None:
        choices = literal_choices(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            where = f"{type(self).__name__}.{f.name}"
            if f.name in choices:
                allowed = choices[f.name]
                if value not in allowed or isinstance(value, bool):
                    shown = ", ".join("null" if v is None else str(v) for v in allowed)
                    raise ConfigError(f"{where}: {value!r} is not one of {shown}")
                continue
            meta = f.metadata
            if not meta or "lo" not in meta:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"{where}: expected a finite number, got {value!r}")
            lo, hi = meta.get("lo"), meta.get("hi")
            if lo is not None and (value <= lo if meta.get("lo_open") else value < lo):
                raise ConfigError(f"{where}: {value!r} must be {'>' if meta.get('lo_open') else '>='} {lo:g}")
            if hi is not None and value > hi:
                raise ConfigError(f"{where}: {value!r} must be <= {hi:g}")


# --------------------------------------------------------------------------- data preparation
@dataclass(frozen=True)
class StableConfig(RangeChecked):
    """Planar-stable pose computation (docs/method/data-preparation.md#stable-poses).

    Attributes:
        coplanar_tol_rad: hull triangles whose normals differ by less than this angle (and that
            lie in one plane within ``coplanar_dist_m``) are merged into one resting face.
        coplanar_dist_m: plane-distance tolerance for that merge, metres.
        knife_edge_m: a centre of mass whose projection lies closer than this to an edge of the
            support polygon across which the object would roll onto a lower face is a knife
            edge, not a stable pose (metres).
        knife_edge_rel: the same, relative to the object's largest extent; the larger of the
            two tolerances applies (kept small so that thin objects lying flat stay stable).
        min_probability: poses whose quasi-static probability is below this are dropped.
        axis_aligned: keep only resting faces whose outward normal is a mesh-frame axis, so
            every pose's rotation is a signed permutation (BlockOut: a polycube resting on a
            diagonal hull face is physically stable but is not one of the game's poses).
        keep_knife_edges: with ``axis_aligned``, also keep an axis-aligned face on whose support
            polygon's edge the centre of mass projects (within the knife-edge tolerance): BlockOut's
            Z tetromino standing on its end. Such a pose is a balance point, so it is kept
            whatever the simulator check measures, and its evidence says why.
    """

    coplanar_tol_rad: float = bounded(math.radians(1.0), 0.0)
    coplanar_dist_m: float = bounded(1e-4, 0.0)
    knife_edge_m: float = bounded(1e-3, 0.0)
    knife_edge_rel: float = bounded(0.005, 0.0)
    min_probability: float = bounded(0.0, 0.0, 1.0)
    axis_aligned: bool = False
    keep_knife_edges: bool = False


@dataclass(frozen=True)
class VerifyConfig(RangeChecked):
    """Simulator check of each stable pose: dropped on a plane, it must not topple.

    The check is docs/method/data-preparation.md#simulator-check.

    Attributes:
        enabled: skip the check entirely when False (poses are then unverified).
        max_drift_m: allowed horizontal centre-of-mass displacement, metres.
        max_rotation_rad: allowed rotation between the released and the settled pose.
        sim_time_s: simulated seconds after release.
        time_step_s: physics time step, seconds.
        drop_height_m: clearance above the plane at release, metres.
        friction: lateral friction of object and plane.
        tilt_rad: besides the nominal drop, the pose is dropped tilted by this angle about the
            world x and y axes; all drops must come back to the nominal pose. This rejects poses
            balanced on an edge or a vertex, which a perfectly symmetric nominal drop keeps
            (a cube on its edge stays up in PyBullet). 0 disables the tilted drops.
    """

    enabled: bool = True
    max_drift_m: float = bounded(0.01, 0.0)
    max_rotation_rad: float = bounded(math.radians(8.0), 0.0)
    sim_time_s: float = bounded(1.5, 0.0, lo_open=True)
    time_step_s: float = bounded(1.0 / 240.0, 0.0, lo_open=True)
    drop_height_m: float = bounded(0.002, 0.0)
    friction: float = bounded(0.7, 0.0)
    tilt_rad: float = bounded(math.radians(1.0), 0.0, math.pi / 4)


@dataclass(frozen=True)
class DedupConfig(RangeChecked):
    """Rotation-symmetric duplicate removal (docs/method/data-preparation.md#duplicate-poses-algorithm-2, Algorithm 2).

    Attributes:
        c: a pose whose voxel XOR with an already kept pose, divided by its own occupied voxel
            count, is at most ``c`` is dropped as a duplicate.
        voxel_pitch_m: voxel edge length of the shared grid, metres.
        max_yaw_ties: at most this many equally canonical yaws (ties of the min-AABB criteria
            caused by a symmetric footprint) are tried per pose when matching.
    """

    c: float = bounded(0.1, 0.0)
    voxel_pitch_m: float = bounded(0.004, 0.0, lo_open=True)
    max_yaw_ties: int = bounded(24, 1)


@dataclass(frozen=True)
class DecomposeConfig(RangeChecked):
    """Convex decomposition with CoACD (docs/method/data-preparation.md#convex-decomposition).

    Attributes:
        preset: ``fast``, ``default`` or ``fine`` (CoACD concavity threshold and search effort).
        max_hulls: cap on the number of convex parts (CoACD ``max_convex_hull``).
        max_hull_vertices: cap on vertices per part.
        convex_tol: an object whose volume is within this fraction of its hull's is treated as
            convex and not decomposed.
        timeout_s: time limit for CoACD on one object, in a child process, with ``prepare
            --workers 0``; with worker processes ``--timeout`` limits each whole object instead
            (and a ``--set`` of this field is refused).
        preprocess: CoACD ``preprocess_mode`` (``off`` is right for watertight input).
        seed: CoACD's random seed; fixed so a decomposition is reproducible.
        drop_detached_parts: drop the source convex parts that lie outside the watertight body
            (less than 1% of their volume inside it): the pieces of the disconnected bodies the
            watertight stage drops as specks. Kept, such a part is collision geometry that the
            object's heightmaps (made from the mesh) do not show, so a placement can release it
            inside a wall or a neighbour, and the simulation blows up. False reproduces builds
            made before this field existed, for comparisons only.
    """

    preset: Literal["fast", "default", "fine"] = "default"
    max_hulls: int = 16
    max_hull_vertices: int = 64
    convex_tol: float = 0.01
    timeout_s: float = 120.0
    preprocess: Literal["off", "on", "auto"] = "off"
    seed: int = 0
    drop_detached_parts: bool = True


@dataclass(frozen=True)
class WatertightConfig(RangeChecked):
    """Watertight reconstruction of broken meshes (docs/method/data-preparation.md#watertight-reconstruction).

    Attributes:
        backend: ``auto`` (pass through / union parts / TSDF), ``tsdf`` or ``voxel``.
        resolution: voxels along the largest extent.
        n_views: virtual depth cameras for TSDF fusion.
        face_budget: decimate the reconstruction to at most this many faces.
        max_volume_drift: reject when |V_after - V_before| / V_before exceeds this (when the
            input volume is meaningful).
        max_surface_dist_rel: reject when the mean sampled surface distance to the input,
            relative to the largest extent, exceeds this.
        min_input_coverage: reject when less than this fraction of the input surface lies
            within two voxels of the result (stray triangles, soups that enclose nothing).
        max_dropped_volume_frac: bodies other than the largest are dropped as specks when
            together they hold at most this fraction of the volume; otherwise the object is
            rejected as several disconnected bodies (one rigid object must be one piece).
        max_input_faces: larger inputs are vertex-clustered at half a voxel before fusion.
        max_pass_faces: pass-through meshes above this are simplified (manifold3d) to
            ``face_budget``; smaller ones pass unchanged.
        qa_samples: surface points sampled for the QA distances.
    """

    backend: Literal["auto", "tsdf", "voxel"] = "auto"
    resolution: int = bounded(96, 8)
    n_views: int = bounded(48, 1)
    face_budget: int = bounded(4000, 4)
    max_volume_drift: float = bounded(0.25, 0.0)
    max_surface_dist_rel: float = bounded(0.05, 0.0)
    min_input_coverage: float = bounded(0.5, 0.0, 1.0)
    max_dropped_volume_frac: float = bounded(0.05, 0.0, 1.0)
    max_input_faces: int = bounded(200_000, 4)
    max_pass_faces: int = bounded(50_000, 4)
    qa_samples: int = bounded(2000, 1)


#: how a source's objects are sized for the bin (see :class:`ScaleConfig`)
ScaleMode = Literal["auto", "per_object", "folder", "none"]


@dataclass(frozen=True)
class ScaleConfig(RangeChecked):
    """How the recipes size a source's objects for the bin (the README's "Scale rule").

    Attributes:
        mode: ``folder``: one factor for the whole source (relative sizes kept); ``per_object``:
            each object gets its own largest extent, drawn uniformly in
            ``[draw_low, draw_high] x`` the typical extent (seeded by ``seed`` and the object's
            name); ``none``: sizes as read (metres); ``auto``: ``folder``, unless the source's
            sizes spread more than ``max_spread`` (then ``per_object``, with a warning naming
            the spread).
        max_spread: ``auto``'s threshold on a source's size spread: the ratio of the 90th to
            the 10th percentile of its objects' largest extents (percentiles of the logarithm,
            so two objects a 100x apart spread 40x). Mixed mm / cm / m files spread ~1000x.
        draw_low / draw_high: the per-object draw, relative to the typical extent.
        min_extent_m: an object whose largest extent ends below this (after scaling) is
            rejected with that reason, metres (a speck cannot settle or be voxelised).
    """

    mode: ScaleMode = "auto"
    max_spread: float = 10.0
    draw_low: float = 0.6
    draw_high: float = 1.4
    min_extent_m: float = 0.01

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.max_spread >= 1.0:
            raise ConfigError(f"scale.max_spread: must be >= 1, got {self.max_spread}")
        if not 0.0 < self.draw_low <= self.draw_high:
            raise ConfigError(f"scale.draw_low / draw_high: need 0 < draw_low <= draw_high, "
                              f"got {self.draw_low} and {self.draw_high}")
        if not self.min_extent_m >= 0.0:
            raise ConfigError(f"scale.min_extent_m: must be >= 0, got {self.min_extent_m}")


@dataclass(frozen=True)
class SourceConfig:
    """Reading ``--source`` files.

    Attributes:
        max_file_mb: a source file larger than this (megabytes, 10^6 bytes) is rejected before
            it is read, with that reason: parsing is not under the per-object time limit, and
            a 2 GB OBJ takes minutes to fail.
    """

    max_file_mb: float = 256.0

    def __post_init__(self) -> None:
        if not self.max_file_mb > 0:
            raise ConfigError(f"source.max_file_mb: must be > 0, got {self.max_file_mb}")

    @property
    def max_file_bytes(self) -> int:
        """``max_file_mb`` in bytes."""
        return int(self.max_file_mb * 1e6)


@dataclass(frozen=True)
class BlockoutConfig(RangeChecked):
    """The procedural BlockOut source (docs/method/datasets.md).

    Attributes:
        cell_m: cube edge of the polycube cells, metres. 0.059 (the default) is what the
            reference code's BlockOut data is built from and what the method's published
            figures match; the method's text says 6 cm, with which five layers are exactly the
            0.30 m bin height and any settling slop loses the fifth (``--set blockout.cell_m=0.06``).
    """

    cell_m: float = bounded(0.059, 0.0, lo_open=True)


#: how the pieces of a known-optimum instance arrive (CutConfig.arrival)
CutArrival = Literal["stable", "cut"]
CUT_ARRIVALS: tuple[str, ...] = typing.get_args(CutArrival)


@dataclass(frozen=True)
class CutConfig(RangeChecked):
    """Known-optimum instances: pieces cut from a solid (read by the ``cut`` recipes only; :mod:`packbench.build.cut`).

    Attributes:
        mode: ``planar`` (recursive random planar cuts), ``voronoi`` (Voronoi cells of seeded
            points) or ``jigsaw`` (Voronoi cells exchanging vertical tabs: non-convex pieces).
        n_pieces: pieces per instance.
        n_instances: instances (solids) cut; each is one test sequence.
        fill: solid height over the bin height Sz; the solid spans the bin's footprint, so the
            known optimum ``u*`` is ``fill`` less the gaps (see ``gap_m``).
        spread: piece-size spread in [0, 1] (0: pieces of similar volume).
        tabs: jigsaw: probability that a neighbouring pair exchanges a tab (how non-convex).
        tab_size: jigsaw: tab half-width (and half-depth) over the square root of the shared face's area.
        min_volume_ratio: smallest piece volume over the mean piece volume (smaller cuts are redrawn).
        gap_m: the solid is inset by this from the walls and each piece shrunk so that its
            smallest side loses it: put back, pieces do not touch (contact margins would push
            them apart), at the cost of ``u*`` a little below ``fill``.
        replay_drift_m / replay_rotation_rad: how far a piece may move (centre of mass, metres)
            and turn (radians) when its certificate is replayed in the simulator; an instance
            with a piece beyond either, or outside the bin, is not emitted.
        arrival: how the instances' pieces arrive. ``stable``: each in one of its kept stable
            poses, drawn uniformly, as the uniform emitter draws them. ``cut``: each in the
            orientation it was cut in (kept as one more pose, flagged ``source_orientation``,
            which need not rest on a plane), so that the certificate is reachable at rotation
            0 up to the candidate grid.
    """

    mode: Literal["planar", "voronoi", "jigsaw"] = "voronoi"
    n_pieces: int = bounded(8, 1, 256)
    n_instances: int = bounded(3, 1, 100_000)
    fill: float = bounded(0.85, 0.0, 1.0, lo_open=True)
    spread: float = bounded(0.5, 0.0, 1.0)
    tabs: float = bounded(0.5, 0.0, 1.0)
    tab_size: float = bounded(0.2, 0.0, 0.5, lo_open=True)
    min_volume_ratio: float = bounded(0.1, 0.0, 1.0)
    gap_m: float = bounded(0.0005, 0.0, 0.01)
    replay_drift_m: float = bounded(0.005, 0.0)
    replay_rotation_rad: float = bounded(0.05, 0.0)
    arrival: CutArrival = "stable"

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("n_pieces", "n_instances"):
            if not isinstance(getattr(self, name), int):
                raise ConfigError(f"CutConfig.{name}: expected an integer, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class PrepareConfig(RangeChecked):
    """Everything that determines a prepared dataset's content (and so its hash).

    Attributes:
        container: the bin the dataset is meant for (recorded in the manifest).
        n_points: surface points stored per object (float32 NPZ).
        target_extent_m: recipe scale rule — objects are scaled uniformly so that their largest
            extent equals this (0 disables rescaling).
        stable / verify / dedup / decompose / watertight: stage configs.
        blockout: the procedural BlockOut source (read by the ``blockout`` recipe only).
        cut: the known-optimum pieces (read by the ``cut`` recipes only).
        scale: how recipes size source objects for the bin, and the minimum object size.
        source: limits on reading source files.
        seed: seed for surface sampling, per-object size draws and any stochastic stage.
    """

    container: Container = field(default_factory=Container)
    n_points: int = bounded(4096, 1)
    target_extent_m: float = bounded(0.0, 0.0)
    stable: StableConfig = field(default_factory=StableConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    dedup: DedupConfig = field(default_factory=DedupConfig)
    decompose: DecomposeConfig = field(default_factory=DecomposeConfig)
    watertight: WatertightConfig = field(default_factory=WatertightConfig)
    blockout: BlockoutConfig = field(default_factory=BlockoutConfig)
    cut: CutConfig = field(default_factory=CutConfig)
    scale: ScaleConfig = field(default_factory=ScaleConfig)
    source: SourceConfig = field(default_factory=SourceConfig)
    seed: int = 0


# --------------------------------------------------------------------------- environment
#: what an object that leaves the bin does (EnvConfig.fallout)
FalloutRule = Literal["end", "discard"]
FALLOUT_RULES: tuple[str, ...] = typing.get_args(FalloutRule)
#: how the container heightmap is read (SimConfig.heightmap)
HeightmapRead = Literal["rays", "cover"]
HEIGHTMAP_READS: tuple[str, ...] = typing.get_args(HeightmapRead)
#: Who answers the heightmap's rays (see :class:`SimConfig`).
RayCast = Literal["bullet", "exact"]
RAY_CASTS: tuple[str, ...] = typing.get_args(RayCast)
#: the geometry the object heightmaps are rasterised from (EnvConfig.object_maps)
ObjectMapGeometry = Literal["parts", "mesh"]
OBJECT_MAP_GEOMETRY: tuple[str, ...] = typing.get_args(ObjectMapGeometry)
#: which action rows the environment offers (EnvConfig.action_space; packbench.env.action_spaces)
ActionSpace = Literal["candidates", "complete", "inline", "orientation", "heuristics"]
ACTION_SPACES: tuple[str, ...] = typing.get_args(ActionSpace)

@dataclass(frozen=True)
class SimConfig(RangeChecked):
    """PyBullet settings (see :mod:`packbench.env.sim` for the measurements behind them).

    Attributes:
        mode: ``full`` (every object simulated; the test protocol), ``partial`` (settled objects
            frozen, training only) or ``kinematic`` (no dynamics).
        time_step_s: physics step, seconds.
        friction: lateral friction, objects and container.
        restitution: 0 (no bounce).
        density_kg_m3: uniform object density; mass = density * volume.
        world_scale: lengths inside PyBullet are metres times this (gravity scaled alike, so
            time stays real); outside :mod:`packbench.env.sim` everything is metres.
        collision_margin_m: Bullet collision margin of object hulls, in real metres.
        solver_iterations: constraint-solver iterations per step.
        contact_erp: Bullet's contact error-reduction parameter (fraction of a penetration
            corrected per step).
        friction_anchor: Bullet's friction anchors (contacts keep their first touch point, which
            stops the slow creep of resting objects).
        cone_friction: Bullet's implicit friction cone (exact Coulomb limit) instead of its two
            clamped friction directions (a pyramid); the cone costs about 30% more per step.
        merge_parts: fuse an object's convex parts whose union is convex before building its
            collision shape: the same solid with fewer hulls, contact points and internal edges
            (BlockOut's unit cubes: about half the cost per step). Off by default because it
            changes outcomes: objects slide over a fused face without catching on the seams
            between cubes, which raised HM by about 0.6 points on BlockOut.
        sleep: in ``full`` mode, put every still body to sleep once a placement has settled
            (static, as a frozen body in ``partial`` mode; see ``sleep_speed``) and wake only
            the sleeping bodies within ``wake_pad_m`` of the new object, of a removed one, or of
            any simulated body once it has moved more than ``wake_move_m`` during the settle (so
            a push or a topple spreads as far as it reaches). A resting pile far from the action
            is then not integrated. Paired over 500 test sequences against the earlier physics
            (every body awake, friction cone, full rescans): BlockOut HM -0.27 +- 0.63 points,
            ``ours`` +0.02 +- 0.19, General HM +0.11 +- 0.28, ``ours`` -0.13 +- 0.22, at about
            half the settle time (see ``benchmarks/results/environment.md``). Off: every object
            is simulated at every step, as in the reference code.
        wake_move_m: hull-vertex displacement (metres, since the body joined the settle) beyond
            which a simulated body wakes the sleeping bodies beside it.
        wake_pad_m: distance (metres) between collision shapes within which a sleeping body
            counts as beside another.
        sleep_speed: with ``sleep``, a body goes to sleep after a settle only if it is slower
            than this (m/s) ...
        sleep_spin: ... and turns slower than this (rad/s); a body still creeping (the rest
            test allows up to ``linear_speed_tol``) stays awake, simulated and watched, as it
            would be without sleeping. Freezing such bodies too left, per General placement,
            0.34 bodies unmoved that an awake pile moves by more than 1 mm, and moved General
            ``ours`` by -0.27 +- 0.21 points.
        release_clearance_m: gap between the object's bottom and the landing height at release.
        rescan_tol_m: after a placement the heightmap is re-cast only under objects that moved
            more than this (metres of hull-vertex displacement since their last scan) or
            arrived or left; 0 (the default) re-casts under any change, which equals a full
            rescan. A tolerance saves rays, but an edge that moved less than it can sit on the
            wrong side of a cell centre; 0.1 mm cost HM about 0.5 points on BlockOut.
        rescan_full_fraction: re-cast the whole map when more than this fraction of it is due.
        heightmap: how the container heightmap is read: ``rays`` (the default, as the reference
            code) casts one ray through each cell centre; ``cover`` also rasterises each
            object's collision parts at its pose and raises a cell to the highest surface over
            it (cells shrunk by 2 mm) wherever that is more than 1 mm above the ray. A centre
            ray misses a wall thinner than a cell standing between two centres (an ABC
            profile's flange, a pipe's rim), and a candidate then lands the next object
            through it (measured on ABC: 5 cm deep after one U profile). ``cover`` is
            conservative at every object's edge as well (an edge reaching over 2 mm into a
            cell claims it, where a ray lets 5 mm pass), so it changes outcomes everywhere;
            ABC's recipe sets it.
        rays: who answers the heightmap's centre rays: ``exact`` (the default;
            :mod:`packbench.env.rays`: each convex part is the intersection of its face planes
            pushed out by the collision margin, and a vertical ray of radius ``ray_radius_m``
            meets it where every plane allows) or ``bullet`` (PyBullet's ``rayTestBatch``, as
            the reference code; with ``ray_radius_m`` 0). Bullet's GJK cast stops once the ray
            is within 0.001 of its units (0.1 mm at ``world_scale`` 10) of a surface: it hits
            what passes that close beside it, somewhere down a steep face, and reads tilted
            faces a little high. Exact rays of that radius cost about 0.3x of Bullet's (General
            0.29x, BlockOut 0.34x; ``benchmarks/rays.py``). Paired against the earlier physics
            (Bullet's rays, every body awake, friction cone, full rescans): BlockOut HM
            -0.14 +- 0.32 points over 2000 test sequences, ``ours`` -0.03 +- 0.18, General HM
            +0.23 +- 0.28, ``ours`` -0.20 +- 0.23 (500 each). Lines (radius 0) moved General
            ``ours`` by -0.25 +- 0.20 against Bullet's rays, with more objects out of the bin.
        ray_radius_m: the exact rays' radius (metres): a ray hits whatever passes within this
            distance of its line, measured across it (each face plane is pushed out by this
            times the horizontal part of its normal: flat tops read the same, a wall this close
            beside the centre is hit); at most 1 mm, the reach of the rescan around a moved
            object. The default, 1e-4, is Bullet's own tolerance at ``world_scale`` 10 (0.001
            units); 0 gives lines; ``rays = "bullet"`` needs 0.
        linear_speed_tol: an object is at rest below this speed (m/s) ...
        angular_speed_tol: ... and below this angular speed (rad/s).
        check_every: test the rest condition every this many steps.
        rest_checks: consecutive calm checks needed to call the scene settled.
        min_sim_time_s: never call a placement settled before this much simulated time.
        max_sim_time_s: hard cap of simulated seconds per placement.
        unstable_speed: any object faster than this (m/s) marks the simulation unstable.
        unstable_energy_factor: kinetic energy above this multiple of the potential energy
            released since the drop (plus a small floor) marks the simulation unstable.
    """

    mode: SimMode = "full"
    time_step_s: float = bounded(1.0 / 240.0, 0.0, lo_open=True)
    friction: float = bounded(0.7, 0.0)
    restitution: float = bounded(0.0, 0.0, 1.0)
    density_kg_m3: float = bounded(500.0, 0.0, lo_open=True)
    world_scale: float = bounded(10.0, 0.0, lo_open=True)
    collision_margin_m: float = bounded(1e-4, 0.0)
    solver_iterations: int = bounded(50, 1)
    contact_erp: float = bounded(0.2, 0.0, 1.0, lo_open=True)
    friction_anchor: bool = True
    cone_friction: bool = False
    merge_parts: bool = False
    sleep: bool = True
    wake_move_m: float = bounded(5e-4, 0.0)
    wake_pad_m: float = bounded(3e-3, 0.0)
    sleep_speed: float = bounded(5e-4, 0.0)
    sleep_spin: float = bounded(5e-3, 0.0)
    release_clearance_m: float = bounded(0.002, 0.0)
    rescan_tol_m: float = bounded(0.0, 0.0)
    rescan_full_fraction: float = bounded(0.5, 0.0, 1.0)
    heightmap: HeightmapRead = "rays"
    rays: RayCast = "exact"
    ray_radius_m: float = bounded(1e-4, 0.0, 1e-3)
    linear_speed_tol: float = bounded(0.01, 0.0, lo_open=True)
    angular_speed_tol: float = bounded(0.2, 0.0, lo_open=True)
    check_every: int = bounded(6, 1)
    rest_checks: int = bounded(2, 1)
    min_sim_time_s: float = bounded(0.05, 0.0)
    max_sim_time_s: float = bounded(2.0, 0.0, lo_open=True)
    unstable_speed: float = bounded(5.0, 0.0, lo_open=True)
    unstable_energy_factor: float = bounded(3.0, 0.0, lo_open=True)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.ray_radius_m > 0 and self.rays != "exact":
            raise ConfigError(f"SimConfig.ray_radius_m: {self.ray_radius_m!r} needs rays=exact (Bullet's rays "
                              f"have their own tolerance); with rays={self.rays!r} set ray_radius_m=0")


#: Subsets of a dataset's shapes that sequences may draw from (see :class:`ShapeSplitConfig`).
ShapeSubset = Literal["all", "seen", "unseen"]
SHAPE_SUBSETS: tuple[str, ...] = typing.get_args(ShapeSubset)


@dataclass(frozen=True)
class ShapeSplitConfig(RangeChecked):
    """Which of the dataset's shapes the sequences draw from: the unseen-shape split (docs/method/protocol.md).

    A seeded ``fraction`` of the shapes is held out (*unseen*), per category on a dataset whose
    own emitter is the category one (Kitchen), over all shapes otherwise; the rest are *seen*.
    Training on ``seen`` and testing on ``unseen`` (and ``all``) measures generalisation to
    new shapes. The split depends only on the dataset's object names (and categories),
    ``fraction`` and ``seed``: see :func:`packbench.datasets.sequences.held_out_shapes`.

    Attributes:
        subset: ``all`` (every shape; the default), ``seen`` or ``unseen``.
        fraction: share of each group's shapes held out, in (0, 1); a group of n >= 2 shapes
            holds out round(fraction * n) of them, at least 1 and at most n - 1; a group of one
            shape is never held out.
        seed: seed of the split (independent of the sequences' seed).
    """

    subset: ShapeSubset = "all"
    fraction: float = bounded(0.2, 0.0, 1.0, lo_open=True)
    seed: int = bounded(0, 0)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.fraction >= 1.0:
            raise ConfigError(f"ShapeSplitConfig.fraction: {self.fraction!r} must be < 1 (some shapes must be seen)")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ConfigError(f"ShapeSplitConfig.seed: expected an integer >= 0, got {self.seed!r}")


#: Environment fields (dotted, below ``env``) added after the behaviour they set existed, with
#: the value that reproduces what packbench did before: a run folder that never recorded the
#: field ran with this, not with today's default. The run-folder setup guard compares with it.
ENV_BEFORE_FIELD: dict[str, Any] = {
    "sim.cone_friction": True,
    "sim.merge_parts": False,
    "sim.rescan_tol_m": 0.0,
    "sim.rays": "bullet",
    "sim.ray_radius_m": 0.0,
    "sim.sleep": False,
    "object_maps": "mesh",
}


@dataclass(frozen=True)
class EnvConfig(RangeChecked):
    """The packing environment (docs/method/problem.md, observation.md, candidates.md).

    Attributes:
        container: the bin.
        dh: heightmap cell size, metres (the method's Δh = 1 cm).
        dg: FLB grid stride in cells (Δg = 2).
        dz: region-connectivity height tolerance, metres (Δz = 1 cm).
        dtheta: in-plane rotation step, radians (π/4; π/2 for BlockOut).
        n_candidates: candidates kept and padded to (N = 500).
        n_points: points in the observed cloud (1024).
        noise_sigma: Gaussian point noise relative to the AABB diagonal (0 = none).
        buffer_size: K (1 = strictly online).
        reward_scale: w * volume(C); per-placement reward is ``reward_scale * v / volume(C)``.
        bounds_tol_m: the container's one tolerance, metres: a candidate's top may exceed Sz by
            this much, and an object at rest may leave the bin's box (sides, floor, top) by this
            much before it is out. A settled layer reads a fraction of a millimetre above its
            ideal height (collision margins, rest gaps), so an exact top test would forbid
            exactly fitting layers (five 6 cm BlockOut layers in the 0.30 m bin).
        shapes: which shapes the environment's sequences draw from (the unseen-shape split;
            ``--set env.shapes.subset=seen`` trains on the seen shapes only).
        fallout: what an object that ends outside the bin does: ``end`` the episode (the
            method's text) or ``discard`` it (the reference code: removed, not counted, the
            episode goes on).
        object_maps: the geometry the object's bottom/top heightmaps (landing heights, the
            heuristics' scores, the kinematic map update) are rasterised from: ``parts``, the
            convex collision parts the simulator uses (as the reference code, which rasterises
            its V-HACD meshes), or ``mesh``, the watertight visual mesh. Where the parts fill a
            cavity of the mesh (a bowl, a pipe's bore) the mesh's maps offer placements inside
            it that the simulator cannot honour: the object is released into collision
            geometry the candidates never saw and the simulation blows up (``unstable``).
            ``mesh`` reproduces runs made before this setting.
        action_space: the action rows offered to the methods that act on the environment's
            rows (the learned policy, the ``*-candidates`` heuristics; the method's action-space
            ablations, :mod:`packbench.env.action_spaces`): ``candidates`` (the convex-vertex
            candidates), ``complete`` (every feasible θ x Δg-grid position, sorted by lz and
            truncated to ``n_candidates``), ``inline`` (per θ and grid lx, the ly of lowest
            lz), ``orientation`` (per θ, the grid position of lowest lz) or ``heuristics`` (one
            row per heuristic's choice on the candidates). Methods that scan the
            resolution-complete set themselves (``hm``, ``blbf``, ...) refuse any but ``candidates``.
        sim: physics settings.
    """

    container: Container = field(default_factory=Container)
    dh: float = bounded(0.01, 0.0, lo_open=True)
    dg: int = bounded(2, 1)
    dz: float = bounded(0.01, 0.0)
    dtheta: float = bounded(math.pi / 4, 0.0, 2 * math.pi, lo_open=True)
    n_candidates: int = bounded(500, 1)
    n_points: int = bounded(1024, 1)
    noise_sigma: float = bounded(0.0, 0.0)
    buffer_size: int = bounded(1, 1)
    reward_scale: float = bounded(10.0, 0.0, lo_open=True)
    bounds_tol_m: float = bounded(0.005, 0.0)
    fallout: FalloutRule = "end"
    object_maps: ObjectMapGeometry = "parts"
    action_space: ActionSpace = "candidates"
    shapes: ShapeSplitConfig = field(default_factory=ShapeSplitConfig)
    sim: SimConfig = field(default_factory=SimConfig)


# --------------------------------------------------------------------------- helpers
def checked_env(env: Any, where: str, mode: str | None = None) -> dict:
    """A command's EnvConfig overrides, checked before any work: every key and value valid.

    Args:
        env: the overrides (a nested dict).
        where: the owner's name in errors (``TrainConfig.env``).
        mode: the command's default physics: filled in as ``sim.mode`` when not given, so the
            command's record says which physics ran.

    Returns:
        ``env``, with ``sim.mode`` filled in (a new dict when it was).

    Raises:
        ConfigError: ``env`` or its ``sim`` / ``shapes`` group is not a mapping, or a key or
            value EnvConfig refuses.
    """
    if not isinstance(env, dict):
        raise ConfigError(f"{where}: expected a mapping of settings (--set env.KEY=VALUE), got {env!r}")
    for key in ("sim", "shapes"):
        if key in env and not isinstance(env[key], dict):
            raise ConfigError(f"{where}.{key}: expected a group of settings (--set env.{key}.KEY=VALUE), "
                              f"got {env[key]!r}")
    if mode is not None and "mode" not in env.get("sim", {}):
        env = {**env, "sim": {**env.get("sim", {}), "mode": mode}}
    from_dict(EnvConfig, env, where)
    return env


def to_dict(cfg: Any) -> Any:
    """Recursively convert a config dataclass into plain JSON-able data."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg


def from_dict(cls: type, data: Any, where: str = "") -> Any:
    """Build ``cls`` from a (possibly partial) dict; unknown keys are an error naming the key."""
    if not dataclasses.is_dataclass(cls):
        return data
    if isinstance(data, cls):
        return data
    if cls is Container and isinstance(data, (list, tuple)):
        return Container.from_list(data)
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"{where or cls.__name__}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}"
        )
    kwargs = {}
    for key, value in data.items():
        hint = hints[key]
        sub = f"{where}.{key}" if where else key
        if dataclasses.is_dataclass(hint):
            kwargs[key] = from_dict(hint, value, sub)
        else:
            kwargs[key] = _coerce(hint, value, sub)
    return cls(**kwargs)


def _coerce(hint: Any, value: Any, where: str) -> Any:
    args = typing.get_args(hint)
    if typing.get_origin(hint) is Literal:  # checked once, by the config's construction (RangeChecked)
        return value
    if value is None and type(None) in args:
        return None
    if len(args) == 2 and type(None) in args:  # Optional[X]: coerce to X
        hint = next(a for a in args if a is not type(None))
    if hint is float:
        if isinstance(value, str):  # YAML 1.1 reads "5e-5" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                raise ConfigError(f"{where}: expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int and isinstance(value, bool):
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if hint in (int, str, bool) and not isinstance(value, hint):
        if hint is int and isinstance(value, float) and value.is_integer():
            return int(value)
        raise ConfigError(f"{where}: expected {hint.__name__}, got {value!r}")
    return value


def config_hash(cfg: Any, exclude: tuple[str, ...] = ()) -> str:
    """SHA-256 (hex, first 16 chars) of the canonical JSON of a config, minus ``exclude`` keys."""
    d = to_dict(cfg)
    for key in exclude:
        d.pop(key, None)
    return hashlib.sha256(canonical_json(d).encode()).hexdigest()[:16]


def flatten(d: dict, prefix: str = "") -> dict:
    """A nested dict as ``{"a.b.c": value}`` (the dotted paths ``--set`` spells)."""
    out = {}
    for k, v in d.items():
        out.update(flatten(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def with_overrides(cfg: Any, overrides: dict) -> Any:
    """Return ``cfg`` with a nested dict of overrides applied (recipe semantics)."""
    merged = deep_merge(to_dict(cfg), overrides)
    return from_dict(type(cfg), merged)


def deep_merge(base: dict, over: dict) -> dict:
    """``base`` with ``over`` on top, merging nested dicts key by key (neither is modified)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def load_yaml(path: str | Path) -> dict:
    """Read a YAML recipe file into a dict, with an error naming the file on failure."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read recipe: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a recipe must be a mapping at the top level")
    return data
