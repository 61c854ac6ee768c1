"""The packing episode logic (docs/method/problem.md, observation.md, candidates.md), independent of gymnasium.

:class:`PackingCore` owns one PyBullet world (:class:`~packbench.env.sim.PackingSim`), the
container heightmap, the object-map cache and the buffer. A decision is::

    obs = core.observe(action_set)        # heightmap, canonical clouds, action rows per slot
    outcome = core.commit(slot, row)      # place, simulate to rest, test bounds, rescan

The gymnasium wrapper (:mod:`packbench.env.packing_env`), the benchmark runner and the training
actors all drive this class, so every method is scored by exactly the same rules.

Placement model: candidate row ``(θ, lx, ly, lz)`` puts the object (in its arrival pose,
canonical frame, then rotated by θ about z) with the FLB corner of its rotated AABB at
``(lx, ly, lz)``; the simulator releases it ``release_clearance_m`` higher and lets it settle.
Success requires every object to be inside the bin (walls, floor, top Sz, with
``EnvConfig.bounds_tol_m``, the same tolerance the candidate filter allows over the top) once
at rest. Otherwise, under ``fallout="end"`` (the method's text) the episode ends with reward 0
for that step; under ``fallout="discard"`` (the reference code) the objects that left the bin
are removed from it, are not counted, and the episode goes on.

The core alone decides when an episode ends (``state.done``, ``state.reason``): at the end of
the sequence, when no buffered object has a valid candidate (found by :meth:`PackingCore.observe`),
or on a failed placement.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from packbench.config import EnvConfig
from packbench.datasets.store import PreparedDataset
from packbench.types import Candidates, Item, ItemInfo, ItemSequence, Observation, Placement

__all__ = ["PackingCore", "StepOutcome"]

_MAPS_FORMAT = "m2"  # the object-maps file layout (see _save_maps); in each file's name


@dataclass
class StepOutcome:
    """Result of :meth:`PackingCore.commit`.

    Attributes:
        reward: ``reward_scale * volume / V(C)`` on success, 0 on failure.
        terminated: the episode is over.
        reason: ``""`` while running, else the termination reason.
        placement: what was committed (None when the action was invalid).
        sim_seconds: wall seconds spent in physics + heightmap rescan.
        settle_steps: physics steps of this placement.
    """

    reward: float
    terminated: bool
    reason: str
    placement: Placement | None
    sim_seconds: float = 0.0
    settle_steps: int = 0


@dataclass
class _EpisodeState:
    sequence: ItemSequence
    next_index: int = 0
    buffer: list[Item] = field(default_factory=list)
    placements: list[Placement] = field(default_factory=list)
    done: bool = False
    reason: str = ""
    n_discarded: int = 0
    packed_bodies: dict[int, tuple] = field(default_factory=dict)  # body -> (volume, AABB volume, placement)

    @property
    def packed_volume(self) -> float:
        """m^3 of the objects in the bin (summed in packing order)."""
        return sum((v for v, _, _ in self.packed_bodies.values()), 0.0)

    @property
    def packed_aabb_volume(self) -> float:
        """m^3 of the packed objects' initial AABBs."""
        return sum((a for _, a, _ in self.packed_bodies.values()), 0.0)


class PackingCore:
    """One bin, one episode at a time.

    Args:
        dataset: the prepared dataset the sequences refer to.
        cfg: environment config (its container must match the dataset's).
    """

    def __init__(self, dataset: PreparedDataset, cfg: EnvConfig = EnvConfig()):
        from packbench.env.heightmap import ObjectMapCache, rotation_grid
        from packbench.env.sim import PackingSim

        if tuple(round(v, 6) for v in dataset.container.size) != tuple(round(v, 6) for v in cfg.container.size):
            raise ValueError(
                f"dataset {dataset.name!r} was prepared for container {dataset.container.size} m "
                f"but the environment uses {cfg.container.size} m"
            )
        self.dataset = dataset
        self.cfg = cfg
        self.container = cfg.container
        self.thetas = rotation_grid(cfg.dtheta)
        self.sim = PackingSim(cfg.container, cfg.sim)
        self.maps = ObjectMapCache(self._mesh_provider, cfg.dh)
        self._meshes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._points: dict[str, np.ndarray] = {}
        self.heightmap = np.zeros(cfg.container.grid_shape(cfg.dh), np.float32)
        self.state: _EpisodeState | None = None
        self._rng = np.random.default_rng(0)
        self.timings = {"candidates_s": 0.0, "physics_s": 0.0}

    # ------------------------------------------------------------------ data access
    def _mesh_provider(self, name: str, pose: int):
        """The triangles the object maps are rasterised from (``cfg.object_maps``), and the pose."""
        if name not in self._meshes:
            if self.cfg.object_maps == "parts":
                from packbench.datasets.hulls import concat_parts

                # the union's lowest and highest surface per cell are those of the triangle soup
                self._meshes[name] = concat_parts(self.dataset.load_parts(name))
            else:
                self._meshes[name] = self.dataset.load_mesh(name)
        v, f = self._meshes[name]
        return v, f, self.dataset.object(name).poses[pose].transform

    def object_points(self, name: str) -> np.ndarray:
        """The object's surface sample (n, 3), metres in its mesh frame, loaded once."""
        if name not in self._points:
            self._points[name] = self.dataset.load_points(name).astype(np.float64)
        return self._points[name]

    def canonical_cloud(self, item: Item, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) float32 surface cloud in the canonical frame (docs/method/observation.md), resampled each call.

        The pose transform already is the canonical frame (min-AABB yaw, FLB at origin), so
        the conveyor yaw cancels. With ``noise_sigma`` > 0, Gaussian noise of standard
        deviation ``noise_sigma * AABB diagonal`` is added.
        """
        pts = self.object_points(item.object)
        T = self.dataset.object(item.object).poses[item.pose].transform
        idx = rng.choice(len(pts), size=n, replace=len(pts) < n)
        p = pts[idx] @ T[:3, :3].T + T[:3, 3]
        if self.cfg.noise_sigma > 0:
            diag = float(np.linalg.norm(np.ptp(p, axis=0)))
            p = p + rng.normal(0.0, self.cfg.noise_sigma * diag, size=p.shape)
        return p.astype(np.float32)

    def object_maps(self, item: Item) -> list:
        """Object heightmaps of an item for every rotation: memory, then disk, then computed.

        Rasterising one (object, pose) costs 2-8 ms per rotation, so the maps are also kept on
        disk under ``<data root>/cache/maps/`` (keyed by the dataset's config hash, Δh, the
        rotation grid and the pose transform): later episodes, workers and runs load them.
        """
        if self.maps.has(item.object, item.pose):
            return self.maps.get_all(item.object, item.pose, self.thetas)
        path = self._map_path(item)
        if path.exists():
            try:
                loaded = _load_maps(path, self.cfg.dh)
                self.maps.put_all(item.object, item.pose, loaded)
                return loaded
            except (OSError, KeyError, ValueError):
                pass  # a torn or stale file: recompute below
        maps = self.maps.precompute(item.object, item.pose, self.thetas)
        _save_maps(path, maps)
        return maps

    def _map_path(self, item: Item):
        import hashlib

        from packbench.paths import cache_root

        T = self.dataset.object(item.object).poses[item.pose].transform
        grid = f"{self.dataset.config_hash}-dh{self.cfg.dh:g}-r{len(self.thetas)}"
        if self.cfg.object_maps != "mesh":
            grid += f"-{self.cfg.object_maps}"
        h = hashlib.sha256(np.round(T, 9).tobytes() + self.thetas.tobytes()).hexdigest()[:16]
        return cache_root() / "maps" / grid / f"{item.object}__{item.pose}__{h}.{_MAPS_FORMAT}.npz"

    def com_height(self, item: Item) -> float:
        """Centre-of-mass height above the AABB bottom in the arrival pose, metres."""
        return float(self.dataset.object(item.object).poses[item.pose].transform[2, 3])

    # ------------------------------------------------------------------ episode
    def reset(self, sequence: ItemSequence, seed: int | None = None) -> None:
        """Start an episode on ``sequence`` (``seed`` drives point resampling and noise)."""
        self.sim.reset()
        self.heightmap = np.zeros(self.container.grid_shape(self.cfg.dh), np.float32)
        self.state = _EpisodeState(sequence)
        self._rng = np.random.default_rng(seed)
        self.timings = {"candidates_s": 0.0, "physics_s": 0.0}
        self._refill()
        if not self.state.buffer:
            self.state.done, self.state.reason = True, "sequence_end"

    def _refill(self) -> None:
        st = self.state
        while len(st.buffer) < self.cfg.buffer_size and st.next_index < len(st.sequence.items):
            st.buffer.append(st.sequence.items[st.next_index])
            st.next_index += 1

    @property
    def utility(self) -> float:
        """Packed volume / bin volume of the episode so far."""
        return 0.0 if self.state is None else self.state.packed_volume / self.container.volume

    @property
    def product_utility(self) -> float:
        """Packed AABB volume / bin volume (can exceed 1 for irregular objects)."""
        return 0.0 if self.state is None else self.state.packed_aabb_volume / self.container.volume

    def candidates_for(self, item: Item, action_set: str = "candidates") -> tuple[Candidates, list]:
        """The action rows of one item on the current heightmap, and its object maps.

        ``action_set="candidates"``: the rows of ``cfg.action_space``
        (:func:`~packbench.env.action_spaces.action_rows`; by default the candidate set);
        ``"complete"``: the resolution-complete set, refused under any other space
        (:func:`~packbench.env.action_spaces.check_action_set`).
        """
        from packbench.env.action_spaces import action_rows, check_action_set
        from packbench.env.candidates import resolution_complete

        check_action_set(None, action_set, self.cfg)
        maps = self.object_maps(item)
        if action_set == "complete":
            return resolution_complete(self.heightmap, maps, self.thetas, self.cfg), maps
        return action_rows(self.cfg.action_space, self.heightmap, maps, self.thetas, self.cfg,
                           com_z=self.com_height(item)), maps

    def observe(self, action_set: str = "candidates", with_points: bool = True) -> Observation:
        """Observation of the current decision (docs/method/observation.md), one candidate set per buffer slot."""
        st = self.state
        if st is None:
            raise RuntimeError("PackingCore.observe before reset")
        t0 = time.perf_counter()
        cands, maps = [], []
        for item in st.buffer:
            c, m = self.candidates_for(item, action_set)
            cands.append(c)
            maps.append(m)
        self.timings["candidates_s"] += time.perf_counter() - t0
        if not any(c.mask.any() for c in cands):  # the bin is full for every buffered object
            st.done, st.reason = True, "no_candidate"
        clouds = (tuple(self.canonical_cloud(it, self.cfg.n_points, self._rng) for it in st.buffer)
                  if with_points else ())
        items = tuple(ItemInfo(tuple(m), self.com_height(it), self.dataset.object(it.object).volume)
                      for it, m in zip(st.buffer, maps))
        return Observation(
            heightmap=self.heightmap.copy(),
            points=clouds[0] if clouds else np.zeros((0, 3), np.float32),
            candidates=cands[0] if cands else _empty_candidates(self.cfg.n_candidates),
            container=self.container,
            dh=self.cfg.dh,
            buffer=tuple(st.buffer),
            candidates_per_item=tuple(cands),
            points_per_item=clouds,
            items=items,
            candidate_seconds=time.perf_counter() - t0,
        )

    def commit(self, slot: int, row: int, obs: Observation) -> StepOutcome:
        """Place buffer slot ``slot`` at row ``row`` of ``obs.candidates_per_item[slot]``."""
        st = self.state
        if st is None or st.done:
            raise RuntimeError("PackingCore.commit on a finished episode; call reset")
        sets = obs.candidates_per_item or (obs.candidates,)
        if row < 0 or not (0 <= slot < len(st.buffer)) or row >= len(sets[slot].mask) or not sets[slot].mask[row]:
            return self._end("no_candidate", None)
        item = st.buffer[slot]
        cands = sets[slot]
        theta, lx, ly, lz = (float(v) for v in cands.actions[row])
        rot = int(cands.rot_index[row])
        maps = obs.items[slot].maps[rot]
        obj = self.dataset.object(item.object)
        T = maps.transform.copy()
        T[:3, 3] += (lx, ly, lz)
        placement = Placement(item.object, item.pose, theta, lx, ly, lz)
        t0 = time.perf_counter()
        if not self._inside(lx, ly, lz, maps.size):  # e.g. a forged or resolution-complete row
            return self._end("out_of_bounds", placement, t0)
        body = self.sim.add_object(self.dataset.path(obj.parts_file), obj.volume, T, item.object)
        res = self.sim.settle(body)
        out = self.sim.out_of_bounds(self.container, self.cfg.bounds_tol_m)
        if res.unstable:
            return self._end("unstable", placement, t0, res.steps)
        if out and self.cfg.fallout == "end":
            return self._end("out_of_bounds", placement, t0, res.steps)
        st.buffer.pop(slot)
        st.packed_bodies[body] = (obj.volume, float(np.prod(maps.size)), placement)
        st.placements.append(placement)
        reward_volume = obj.volume - self._discard(out)
        self._update_heightmap(maps, (int(cands.cell[row, 0]), int(cands.cell[row, 1])), lz, bool(out))
        dt = time.perf_counter() - t0
        self.timings["physics_s"] += dt
        self._refill()
        reward = self.cfg.reward_scale * reward_volume / self.container.volume
        if not st.buffer:
            st.done, st.reason = True, "sequence_end"
        return StepOutcome(reward, st.done, st.reason, placement, dt, res.steps)

    def _discard(self, bodies: list[int]) -> float:
        """``fallout="discard"``: remove ``bodies`` (out of the bin) from the world and the totals.

        Returns the volume they had contributed, m^3.
        """
        st, lost = self.state, 0.0
        for b in bodies:
            vol, _, placement = st.packed_bodies.pop(b)
            st.placements.remove(placement)
            lost += vol
            st.n_discarded += 1
            self.sim.remove_object(b)
        return lost

    def _inside(self, lx: float, ly: float, lz: float, size) -> bool:
        """The placed AABB lies in the container (with ``bounds_tol_m``)."""
        tol, c = self.cfg.bounds_tol_m, self.container
        return (lx >= -tol and ly >= -tol and lz >= -tol and lx + size[0] <= c.sx + tol
                and ly + size[1] <= c.sy + tol and lz + size[2] <= c.sz + tol)

    def _update_heightmap(self, maps, cell: tuple[int, int], lz: float, fell_out: bool) -> None:
        sim = self.cfg.sim
        if sim.mode == "kinematic" and not fell_out:  # the object is exactly where the candidate put it
            w, l = maps.shape
            i, j = cell
            sub = self.heightmap[i:i + w, j:j + l]
            np.maximum(sub, (lz + maps.top).astype(np.float32), out=sub)
        elif sim.mode == "kinematic":  # a removed object: the map from the rays, the rescans' reference
            self.heightmap = self.sim.heightmap(self.cfg.dh)
        else:  # re-cast where objects arrived, left or moved (frozen ones never move in partial mode)
            self.heightmap, _ = self.sim.rescan(self.cfg.dh, self.heightmap, sim.rescan_tol_m,
                                                sim.rescan_full_fraction)

    def _end(self, reason: str, placement: Placement | None, t0: float | None = None, steps: int = 0) -> StepOutcome:
        st = self.state
        st.done, st.reason = True, reason
        dt = 0.0 if t0 is None else time.perf_counter() - t0
        self.timings["physics_s"] += dt
        return StepOutcome(0.0, True, reason, placement, dt, steps)

    def close(self) -> None:
        """Release the PyBullet world."""
        self.sim.close()


def _empty_candidates(n: int) -> Candidates:
    return Candidates(np.zeros((n, 4), np.float32), np.zeros(n, bool), np.full(n, -1, np.int16),
                      np.full((n, 2), -1, np.int16), 0, 0)


def _save_maps(path, maps: list) -> None:
    """One object's maps in one file: each field of all rotations in one array (see :func:`_load_maps`)."""
    from packbench._io import atomic_save_npz

    atomic_save_npz(path, shape=np.array([m.bottom.shape for m in maps], np.int64).reshape(-1, 2),
                    bottom=np.concatenate([m.bottom.ravel() for m in maps]),
                    top=np.concatenate([m.top.ravel() for m in maps]),
                    offset=np.stack([m.offset for m in maps]), transform=np.stack([m.transform for m in maps]),
                    size=np.stack([m.size for m in maps]),
                    scalars=np.array([[m.height, m.theta] for m in maps], np.float64))


def _load_maps(path, dh: float) -> list:
    """The maps :func:`_save_maps` wrote, bit for bit.

    Seven arrays per file whatever the number of rotations: reading an ``.npz`` costs mostly per
    array (about 3 ms for General's 8 rotations stored a field per rotation, 0.5 ms packed).
    """
    from packbench.env.heightmap import ObjectMaps

    with np.load(path, allow_pickle=False) as z:
        shape, bottom, top, offset = z["shape"], z["bottom"], z["top"], z["offset"]
        transform, size, scalars = z["transform"], z["size"], z["scalars"]
    ends = np.cumsum(shape[:, 0] * shape[:, 1]).tolist()
    if not len(shape) == len(offset) == len(transform) == len(size) == len(scalars) or ends[-1:] != [len(bottom)] \
            or len(top) != len(bottom):
        raise ValueError(f"{path}: the object maps' arrays do not agree in length")
    out, start = [], 0
    for k, ((w, l), end) in enumerate(zip(shape.tolist(), ends)):
        out.append(ObjectMaps(bottom[start:end].reshape(w, l), top[start:end].reshape(w, l), float(scalars[k, 0]),
                              float(scalars[k, 1]), offset[k], transform[k], size[k], dh))
        start = end
    return out
