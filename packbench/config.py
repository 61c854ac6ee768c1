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
from typing import Any

from packbench._io import canonical_json
from packbench.types import Container

__all__ = [
    "StableConfig",
    "VerifyConfig",
    "DedupConfig",
    "DecomposeConfig",
    "WatertightConfig",
    "PrepareConfig",
    "SimConfig",
    "EnvConfig",
    "to_dict",
    "from_dict",
    "config_hash",
    "with_overrides",
    "load_yaml",
    "ConfigError",
]


class ConfigError(ValueError):
    """A configuration value or recipe key is invalid."""


# --------------------------------------------------------------------------- data preparation
@dataclass(frozen=True)
class StableConfig:
    """Planar-stable pose computation (SPEC §6.2).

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
    """

    coplanar_tol_rad: float = math.radians(1.0)
    coplanar_dist_m: float = 1e-4
    knife_edge_m: float = 1e-3
    knife_edge_rel: float = 0.005
    min_probability: float = 0.0


@dataclass(frozen=True)
class VerifyConfig:
    """Simulator check of each stable pose (SPEC §6.4): drop on a plane, must not topple.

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
    max_drift_m: float = 0.01
    max_rotation_rad: float = math.radians(8.0)
    sim_time_s: float = 1.5
    time_step_s: float = 1.0 / 240.0
    drop_height_m: float = 0.002
    friction: float = 0.7
    tilt_rad: float = math.radians(1.0)


@dataclass(frozen=True)
class DedupConfig:
    """Rotation-symmetric duplicate removal (SPEC §6.5, Algorithm 2).

    Attributes:
        c: a pose whose voxel XOR with an already kept pose, divided by its own occupied voxel
            count, is at most ``c`` is dropped as a duplicate.
        voxel_pitch_m: voxel edge length of the shared grid, metres.
        max_yaw_ties: at most this many equally canonical yaws (ties of the min-AABB criteria
            caused by a symmetric footprint) are tried per pose when matching.
    """

    c: float = 0.1
    voxel_pitch_m: float = 0.004
    max_yaw_ties: int = 24


@dataclass(frozen=True)
class DecomposeConfig:
    """Convex decomposition with CoACD (SPEC §6.3).

    Attributes:
        preset: ``fast``, ``default`` or ``fine`` (CoACD concavity threshold and search effort).
        max_hulls: cap on the number of convex parts (CoACD ``max_convex_hull``).
        max_hull_vertices: cap on vertices per part.
        convex_tol: an object whose volume is within this fraction of its hull's is treated as
            convex and not decomposed.
        timeout_s: per-object time limit for CoACD (in a worker process).
        preprocess: CoACD ``preprocess_mode`` (``off`` is right for watertight input).
        seed: CoACD's random seed; fixed so a decomposition is reproducible.
        drop_detached_parts: drop the source convex parts that lie outside the watertight body
            (less than 1% of their volume inside it): the pieces of the disconnected bodies the
            watertight stage drops as specks. Kept, such a part is collision geometry that the
            object's heightmaps (made from the mesh) do not show, so a placement can release it
            inside a wall or a neighbour, and the simulation blows up. False reproduces builds
            made before this field existed, for comparisons only.
    """

    preset: str = "default"
    max_hulls: int = 16
    max_hull_vertices: int = 64
    convex_tol: float = 0.01
    timeout_s: float = 120.0
    preprocess: str = "off"
    seed: int = 0
    drop_detached_parts: bool = True


@dataclass(frozen=True)
class WatertightConfig:
    """Watertight reconstruction of broken meshes (SPEC §6.1).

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

    backend: str = "auto"
    resolution: int = 96
    n_views: int = 48
    face_budget: int = 4000
    max_volume_drift: float = 0.25
    max_surface_dist_rel: float = 0.05
    min_input_coverage: float = 0.5
    max_dropped_volume_frac: float = 0.05
    max_input_faces: int = 200_000
    max_pass_faces: int = 50_000
    qa_samples: int = 2000


@dataclass(frozen=True)
class PrepareConfig:
    """Everything that determines a prepared dataset's content (and so its hash).

    Attributes:
        container: the bin the dataset is meant for (recorded in the manifest).
        n_points: surface points stored per object (float32 NPZ).
        target_extent_m: recipe scale rule — objects are scaled uniformly so that their largest
            extent equals this (0 disables rescaling).
        stable / verify / dedup / decompose / watertight: stage configs.
        seed: seed for surface sampling and any stochastic stage.
    """

    container: Container = field(default_factory=Container)
    n_points: int = 4096
    target_extent_m: float = 0.0
    stable: StableConfig = field(default_factory=StableConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    dedup: DedupConfig = field(default_factory=DedupConfig)
    decompose: DecomposeConfig = field(default_factory=DecomposeConfig)
    watertight: WatertightConfig = field(default_factory=WatertightConfig)
    seed: int = 0


# --------------------------------------------------------------------------- environment
@dataclass(frozen=True)
class SimConfig:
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
        release_clearance_m: gap between the object's bottom and the landing height at release.
        linear_speed_tol: an object is at rest below this speed (m/s) ...
        angular_speed_tol: ... and below this angular speed (rad/s).
        check_every: test the rest condition every this many steps.
        rest_checks: consecutive calm checks needed to call the scene settled.
        min_sim_time_s: never call a placement settled before this much simulated time.
        max_sim_time_s: hard cap of simulated seconds per placement.
        unstable_speed: any object faster than this (m/s) marks the simulation unstable.
        unstable_energy_factor: kinetic energy above this multiple of the potential energy
            released since the drop (plus a small floor) marks the simulation unstable.
        bounds_tol_m: an object may exceed the container by this much before it counts as out.
    """

    mode: str = "full"
    time_step_s: float = 1.0 / 240.0
    friction: float = 0.7
    restitution: float = 0.0
    density_kg_m3: float = 500.0
    world_scale: float = 10.0
    collision_margin_m: float = 1e-4
    solver_iterations: int = 50
    contact_erp: float = 0.2
    friction_anchor: bool = True
    release_clearance_m: float = 0.002
    linear_speed_tol: float = 0.01
    angular_speed_tol: float = 0.2
    check_every: int = 6
    rest_checks: int = 2
    min_sim_time_s: float = 0.05
    max_sim_time_s: float = 2.0
    unstable_speed: float = 5.0
    unstable_energy_factor: float = 3.0
    bounds_tol_m: float = 0.01


@dataclass(frozen=True)
class EnvConfig:
    """The packing environment (SPEC §1-§3).

    Attributes:
        container: the bin.
        dh: heightmap cell size, metres (SPEC Δh = 1 cm).
        dg: FLB grid stride in cells (Δg = 2).
        dz: region-connectivity height tolerance, metres (Δz = 1 cm).
        dtheta: in-plane rotation step, radians (π/4; π/2 for BlockOut).
        n_candidates: candidates kept and padded to (N = 500).
        n_points: points in the observed cloud (1024).
        noise_sigma: Gaussian point noise relative to the AABB diagonal (0 = none).
        buffer_size: K (1 = strictly online).
        reward_scale: w * volume(C); per-placement reward is ``reward_scale * v / volume(C)``.
        sim: physics settings.
    """

    container: Container = field(default_factory=Container)
    dh: float = 0.01
    dg: int = 2
    dz: float = 0.01
    dtheta: float = math.pi / 4
    n_candidates: int = 500
    n_points: int = 1024
    noise_sigma: float = 0.0
    buffer_size: int = 1
    reward_scale: float = 10.0
    sim: SimConfig = field(default_factory=SimConfig)


# --------------------------------------------------------------------------- helpers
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


def with_overrides(cfg: Any, overrides: dict) -> Any:
    """Return ``cfg`` with a nested dict of overrides applied (recipe semantics)."""
    merged = _deep_merge(to_dict(cfg), overrides)
    return from_dict(type(cfg), merged)


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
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
