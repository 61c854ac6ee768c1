"""Frozen value types passed between pipeline stages.

Data flows one way::

    raw mesh -> Shape -> (watertight) -> StablePose list -> PreparedObject
             -> PreparedDataset -> ItemSequence -> Observation -> Placement -> EpisodeResult

Conventions (everywhere outside :mod:`packbench.env.sim`):

* lengths in metres, angles in radians, volumes in cubic metres;
* a *pose* is a 4x4 homogeneous transform applied to the object's mesh (in the mesh's own
  frame) that puts it resting on the plane ``z = 0``, canonically rotated about ``z`` and with
  the front-left-bottom (FLB) corner of its axis-aligned bounding box at the origin;
* containers span ``[0, Sx] x [0, Sy] x [0, Sz]``.

Numpy arrays inside frozen dataclasses are not hashed or compared (``eq=False``); treat them
as read-only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "Container",
    "Shape",
    "PoseEvidence",
    "StablePose",
    "drawable_poses",
    "PreparedObject",
    "Item",
    "ItemSequence",
    "Candidates",
    "ItemInfo",
    "Observation",
    "Placement",
    "EpisodeResult",
]


@dataclass(frozen=True)
class Container:
    """An open-top box ``[0, sx] x [0, sy] x [0, sz]`` in metres (docs/method/problem.md default 0.32x0.32x0.30)."""

    sx: float = 0.32
    sy: float = 0.32
    sz: float = 0.30

    @property
    def size(self) -> tuple[float, float, float]:
        """``(sx, sy, sz)``, metres."""
        return (self.sx, self.sy, self.sz)

    @property
    def volume(self) -> float:
        """Volume in m^3."""
        return self.sx * self.sy * self.sz

    def grid_shape(self, dh: float) -> tuple[int, int]:
        """Heightmap shape ``(nx, ny)`` at cell size ``dh`` metres (rounded to the nearest cell)."""
        return (int(round(self.sx / dh)), int(round(self.sy / dh)))

    def to_list(self) -> list[float]:
        """``[sx, sy, sz]`` as JSON numbers, metres."""
        return [float(self.sx), float(self.sy), float(self.sz)]

    @classmethod
    def from_list(cls, values: Any) -> "Container":
        """The container of three sizes ``[sx, sy, sz]``, metres."""
        sx, sy, sz = (float(v) for v in values)
        return cls(sx, sy, sz)


@dataclass(frozen=True, eq=False)
class Shape:
    """A raw or cleaned triangle mesh with where it came from.

    Attributes:
        name: unique, filesystem-safe object id within a dataset.
        vertices: (n, 3) float64, metres.
        faces: (m, 3) int64 indices into ``vertices``.
        provenance: where the mesh came from (``{"kind": "file", "path": ...}`` or a generator
            spec such as ``{"kind": "procedural", "generator": "polycube", ...}``).
        licence: licence string of the source data (SPDX id where one exists).
        parts: optional convex parts shipped by the source, each ``(vertices, faces)``; when
            present and validated convex they replace CoACD.
        category: optional label (Kitchen: ``bowl``, ``board``, ``fruit``).
        scale: the uniform scale factor already applied to reach ``vertices`` from the source.
        source_orientation: also keep the orientation ``vertices`` are given in as a pose
            (:attr:`StablePose.source_orientation`), besides the planar-stable ones.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    provenance: dict = field(default_factory=dict)
    licence: str = "unknown"
    parts: tuple[tuple[np.ndarray, np.ndarray], ...] | None = None
    category: str | None = None
    scale: float = 1.0
    source_orientation: bool = False

    def to_trimesh(self):
        """Return a :class:`trimesh.Trimesh` (no processing beyond trimesh's defaults)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


@dataclass(frozen=True)
class PoseEvidence:
    """What the simulator measured when a pose was dropped on a plane (docs/method/data-preparation.md#simulator-check).

    Attributes:
        drift_m: horizontal displacement of the centre of mass after settling, metres.
        rotation_rad: angle of the relative rotation between the initial and the final pose.
        settle_time_s: simulated seconds until at rest (or the cap).
        stable: True when both are under the verification tolerances.
        note: why a pose is kept although ``stable`` is False (a knife-edge pose admitted by
            ``stable.keep_knife_edges``); empty otherwise.
    """

    drift_m: float
    rotation_rad: float
    settle_time_s: float
    stable: bool
    note: str = ""


@dataclass(frozen=True, eq=False)
class StablePose:
    """One planar-stable resting pose of an object.

    Attributes:
        transform: (4, 4) float64, mesh frame -> resting frame (object on ``z = 0``; after
            canonicalisation also min-AABB yaw and FLB corner at the origin).
        probability: quasi-static probability of landing in this pose (Goldberg et al. 1999);
            probabilities of an object's raw poses sum to 1.
        evidence: simulator verification result, or None before verification.
        merged: indices (into the raw pose list) of the poses this one represents after dedup.
        knife_edge: the centre of mass projects onto the edge of the support polygon (a balance
            point, not strictly stable); only produced with ``stable.keep_knife_edges``.
        source_orientation: the orientation the object's source gave it (the ``cut`` recipes'
            cut orientation with ``cut.arrival: cut``), offered as an arrival although it need
            not rest on a plane; probability 0, never drawn by the sequence emitters (only the
            known-optimum instances use it). See :func:`drawable_poses`.
    """

    transform: np.ndarray
    probability: float
    evidence: PoseEvidence | None = None
    merged: tuple[int, ...] = ()
    knife_edge: bool = False
    source_orientation: bool = False


def drawable_poses(poses) -> list[int]:
    """Indices of the poses a sequence emitter may draw: all but ``source_orientation`` ones."""
    return [k for k, p in enumerate(poses) if not p.source_orientation]


@dataclass(frozen=True, eq=False)
class PreparedObject:
    """A simulation-ready object of a :class:`~packbench.datasets.store.PreparedDataset`.

    Attributes:
        name: object id, unique in the dataset.
        volume: m^3 (of the watertight mesh).
        extents: (3,) AABB size of the watertight mesh in its own frame, metres.
        poses: the surviving (verified, deduplicated) poses.
        mesh_file / parts_file / points_file: paths relative to the dataset root.
        n_hulls: number of convex collision parts.
        category: optional label.
        source: provenance dict.
        licence: licence string.
        qa: quality-assurance record (volumes before/after, watertightness, ...).
    """

    name: str
    volume: float
    extents: tuple[float, float, float]
    poses: tuple[StablePose, ...]
    mesh_file: str
    parts_file: str
    points_file: str
    n_hulls: int
    category: str | None = None
    source: dict = field(default_factory=dict)
    licence: str = "unknown"
    qa: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Item:
    """One arrival of an online sequence: which object, in which stable pose, at which yaw.

    ``yaw`` (radians) is the in-plane rotation on the conveyor (docs/method/protocol.md). The observation's
    point cloud is canonicalised (docs/method/observation.md), so yaw changes what the sensor sees (noise,
    sampling) but not the set of reachable placements.
    """

    object: str
    pose: int
    yaw: float = 0.0


@dataclass(frozen=True)
class ItemSequence:
    """An online problem instance: items in arrival order.

    Attributes:
        items: the arrivals.
        seed: the integer entropy that generated it (or -1 when read from a file without one).
        sequence_id: position in its test set.
        dataset: name of the dataset the objects refer to.
    """

    items: tuple[Item, ...]
    seed: int = -1
    sequence_id: int = 0
    dataset: str = ""

    def __len__(self) -> int:
        return len(self.items)

    def to_json(self) -> dict:
        """One line of a sequences file: id, seed, dataset and ``[object, pose, yaw]`` items."""
        return {
            "sequence_id": self.sequence_id,
            "seed": self.seed,
            "dataset": self.dataset,
            "items": [[it.object, it.pose, round(float(it.yaw), 12)] for it in self.items],
        }

    @classmethod
    def from_json(cls, d: dict) -> "ItemSequence":
        """The sequence of one sequences-file line (the inverse of :meth:`to_json`)."""
        items = tuple(Item(str(o), int(p), float(y)) for o, p, y in d["items"])
        return cls(items, int(d.get("seed", -1)), int(d.get("sequence_id", 0)), str(d.get("dataset", "")))


@dataclass(frozen=True, eq=False)
class Candidates:
    """Candidate placements for one object (docs/method/candidates.md).

    Attributes:
        actions: (N, 4) float32 rows ``(theta, lx, ly, lz)`` — radians and metres; ``lx, ly`` is
            the FLB corner of the rotated object's AABB, ``lz`` the landing height. Padding
            rows are all zero.
        mask: (N,) bool, True for real candidates.
        rot_index: (N,) int16 index into the rotation grid (-1 for padding).
        cell: (N, 2) int16 heightmap cell of the FLB corner (-1 for padding).
        n_valid: number of real rows (they come first, sorted by ``lz``; in the ``heuristics``
            action space in the order of ``labels`` instead).
        n_generated: number of valid candidates before truncation to ``n_candidates``
            (``>= n_valid``; -1 where unknown).
        labels: what each real row stands for where the action space names its rows (the
            ``heuristics`` space: the rule that chose it, ``"ff"``, ``"mtpe"``, ...); empty
            otherwise. ``labels[k]`` belongs to row ``k``.
    """

    actions: np.ndarray
    mask: np.ndarray
    rot_index: np.ndarray
    cell: np.ndarray
    n_valid: int
    n_generated: int = -1
    labels: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class ItemInfo:
    """What the environment tells a method about one buffered item, besides its candidates.

    Attributes:
        maps: the object's heightmaps in its arrival pose, one per rotation of the grid, indexed
            by a candidate row's ``rot_index``: :class:`packbench.env.heightmap.ObjectMaps`
            (``bottom`` / ``top`` (w, l) float32 metres from the AABB bottom, ``height``,
            ``size``, ``transform``, ...; docs/method/observation.md#object-heightmaps).
        com_z: centre-of-mass height above the AABB bottom in the arrival pose, metres (a
            rotation about z does not change it).
        volume: the object's volume, m^3.
    """

    maps: tuple[Any, ...]
    com_z: float
    volume: float


@dataclass(frozen=True, eq=False, kw_only=True)
class Observation:
    """What a method sees before choosing (docs/method/observation.md).

    The per-item tuples are aligned: slot ``k`` of the buffer is ``buffer[k]``, its candidate set
    ``candidates_per_item[k]``, its facts ``items[k]`` and (when the method asked for points)
    its cloud ``points_per_item[k]``. With K = 1 every tuple holds one entry.

    Attributes:
        heightmap: (nx, ny) float32, metres above the container floor, cells of ``dh``.
        points: (P, 3) float32 canonical surface cloud of slot 0 (FLB at origin), metres;
            (0, 3) when the method does not use points.
        candidates: the candidate set of slot 0.
        container: the bin, metres.
        dh: heightmap cell size, metres.
        buffer: the buffered items, in arrival order.
        candidates_per_item: one :class:`Candidates` per buffer slot.
        points_per_item: one (P, 3) float32 cloud per buffer slot (empty without points).
        items: one :class:`ItemInfo` per buffer slot.
        candidate_seconds: wall seconds spent computing the candidate sets of this decision.

    Raises:
        ValueError: ``items`` and ``candidates_per_item`` are not aligned.
    """

    heightmap: np.ndarray
    points: np.ndarray
    candidates: Candidates
    container: Container
    dh: float
    buffer: tuple[Item, ...] = ()
    candidates_per_item: tuple[Candidates, ...] = ()
    points_per_item: tuple[np.ndarray, ...] = ()
    items: tuple[ItemInfo, ...] = ()
    candidate_seconds: float = 0.0

    def __post_init__(self) -> None:
        if len(self.items) != len(self.candidates_per_item):
            raise ValueError(f"Observation: {len(self.items)} item infos for {len(self.candidates_per_item)} "
                             "candidate sets; give one per buffer slot")


@dataclass(frozen=True)
class Placement:
    """A committed placement: object, pose, in-plane rotation and FLB position (metres)."""

    object: str
    pose: int
    theta: float
    x: float
    y: float
    z: float


@dataclass(frozen=True)
class EpisodeResult:
    """Outcome of one episode.

    Attributes:
        method: method id.
        sequence_id: index in the test set.
        utility: packed volume / container volume.
        n_packed: number of objects successfully placed.
        product_utility: sum of packed objects' initial AABB volumes / container volume.
        decision_times: seconds per decision (candidate generation + method inference).
        termination: why the episode ended (``"no_candidate"``, ``"out_of_bounds"``,
            ``"sequence_end"``, ``"unstable"``, ``"timeout"``, ``"error: ..."``).
        placements: the committed placements in order.
        sim_mode: ``"full"``, ``"partial"`` or ``"kinematic"``.
        seed: the sequence seed.
        fallout: the environment's rule for an object that leaves the bin (``"end"`` or
            ``"discard"``).
        n_discarded: objects removed from the bin under ``fallout="discard"`` (not counted).
        candidate_counts: per decision the method made, ``(kept, generated)``: valid candidates
            offered after truncation to ``n_candidates`` and before it, summed over the buffered
            objects (empty in records written before counts were kept).
        picks: per decision, ``(larger, equal, buffered)``: of the ``buffered`` objects the
            method could pack (a valid candidate each), how many were larger than the one it
            packed and how many (itself included) had its volume; for the analysis of buffer
            orderings (:mod:`packbench.bench.picks`; empty in records written before picks were kept).
    """

    method: str
    sequence_id: int
    utility: float
    n_packed: int
    product_utility: float
    decision_times: tuple[float, ...]
    termination: str
    placements: tuple[Placement, ...] = ()
    sim_mode: str = "full"
    seed: int = -1
    fallout: str = "end"
    n_discarded: int = 0
    candidate_counts: tuple[tuple[int, int], ...] = ()
    picks: tuple[tuple[int, int, int], ...] = ()

    def to_json(self) -> dict:
        """The episode-file record (plain JSON data; placements as ``[object, pose, θ, x, y, z]``)."""
        return {
            "method": self.method, "sequence_id": int(self.sequence_id), "utility": float(self.utility),
            "n_packed": int(self.n_packed), "product_utility": float(self.product_utility),
            "decision_times": [float(t) for t in self.decision_times], "termination": self.termination,
            "sim_mode": self.sim_mode, "seed": int(self.seed), "fallout": self.fallout,
            "n_discarded": int(self.n_discarded),
            "candidate_counts": [[int(k), int(g)] for k, g in self.candidate_counts],
            "picks": [[int(a), int(e), int(n)] for a, e, n in self.picks],
            "placements": [[p.object, p.pose, p.theta, p.x, p.y, p.z] for p in self.placements],
        }

    @classmethod
    def from_json(cls, d: dict) -> "EpisodeResult":
        """Inverse of :meth:`to_json`; records written before a field existed get its default."""
        return cls(str(d["method"]), int(d["sequence_id"]), float(d["utility"]), int(d["n_packed"]),
                   float(d["product_utility"]), tuple(float(t) for t in d["decision_times"]), str(d["termination"]),
                   tuple(Placement(*p) for p in d.get("placements", [])), str(d.get("sim_mode", "full")),
                   int(d.get("seed", -1)), str(d.get("fallout", "end")), int(d.get("n_discarded", 0)),
                   tuple((int(k), int(g)) for k, g in d.get("candidate_counts", [])),
                   tuple((int(a), int(e), int(n)) for a, e, n in d.get("picks", [])))
