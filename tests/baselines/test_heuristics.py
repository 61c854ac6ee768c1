"""Heuristic placement baselines (docs/method/heuristics.md) on hand-built scenes with real maps and candidates.

Every scene is a float32 heightmap built by hand, objects are trimesh meshes rasterised with
:func:`object_maps`, and candidate sets come from :func:`resolution_complete` /
:func:`generate_candidates` — exactly what :class:`PackingCore.observe` hands a method.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from scipy.stats import chisquare

from packbench.baselines.heuristics import BLBF, MTPE, FirstFit, HeightmapMin, RandomMethod, heightmap_increase
from packbench.config import EnvConfig
from packbench.env.candidates import generate_candidates, resolution_complete
from packbench.env.heightmap import object_maps, rotation_grid
from packbench.registry import methods
from packbench.types import Container, Item, ItemInfo, Observation

DH = 0.01


def _cfg(nx=12, ny=12, sz=0.20, dtheta=math.pi / 2, **kw):
    return EnvConfig(container=Container(nx * DH, ny * DH, sz), dtheta=dtheta, **kw)


def _box(w, l, h):
    """A box of w x l cells (DH each) and height h metres."""
    return trimesh.creation.box(extents=[w * DH, l * DH, h])


def _scene(H, meshes, cfg, action_set="complete", com_z=None):
    """An Observation as PackingCore.observe builds it: one candidate set and map list per slot."""
    H = np.asarray(H, dtype=np.float32)
    thetas = rotation_grid(cfg.dtheta)
    maps = [[object_maps(m.vertices, m.faces, None, float(t), DH) for t in thetas] for m in meshes]
    fn = resolution_complete if action_set == "complete" else generate_candidates
    cands = tuple(fn(H, mp, thetas, cfg) for mp in maps)
    if com_z is None:
        com_z = [float(m.center_mass[2] - m.bounds[0, 2]) for m in meshes]
    items = tuple(ItemInfo(tuple(mp), float(z), float(m.volume)) for mp, z, m in zip(maps, com_z, meshes))
    return Observation(heightmap=H, points=np.zeros((0, 3), np.float32), candidates=cands[0],
                       container=cfg.container, dh=DH, buffer=tuple(Item(f"obj{k}", 0) for k in range(len(meshes))),
                       candidates_per_item=cands, items=items)


def _pick(method, obs):
    """(slot, rot, (x, y), lz) of the method's choice."""
    slot, row = method.select(obs)
    c = obs.candidates_per_item[slot]
    assert row >= 0 and c.mask[row]
    return slot, int(c.rot_index[row]), tuple(int(v) for v in c.cell[row]), float(c.actions[row, 3])


def _brute_lz(H, bottom, x, y):
    w, l = bottom.shape
    sub = H[x:x + w, y:y + l].astype(np.float64) - bottom.astype(np.float64)
    return max(0.0, float(sub[np.isfinite(bottom)].max()))


def _random_heightmap(rng, nx=12, ny=12, n_blocks=5, zmax=0.15):
    """Stacked axis-aligned blocks, heights on a 5 mm grid (a plausible box scene)."""
    H = np.zeros((nx, ny), np.float32)
    for _ in range(n_blocks):
        x, y = rng.integers(0, nx - 1), rng.integers(0, ny - 1)
        w, l = rng.integers(1, 6), rng.integers(1, 6)
        H[x:x + w, y:y + l] = H[x:x + w, y:y + l].max() + 0.005 * rng.integers(1, int(zmax / 0.005) // 2)
    return np.minimum(H, zmax).astype(np.float32)


# ----------------------------------------------------------------------------- BLBF
@pytest.mark.parametrize("action_set", ["complete", "candidates"])
def test_blbf__takes_back_left_corner_of_empty_bin(action_set):
    # 4 x 2 cells at θ = 0 (2 x 4 at θ = π/2): the back-left corner is FLB (0, 12 - 2); the
    # upright footprint's back-left FLB is only (0, 8), so rotation 0 must win on "back".
    obs = _scene(np.zeros((12, 12)), [_box(4, 2, 0.03)], _cfg(), action_set)
    assert _pick(BLBF(), obs) == (0, 0, (0, 10), 0.0)


def test_blbf__left_before_back_around_obstacle():
    H = np.zeros((12, 12), np.float32)
    H[0:3, 9:12] = 0.15  # a tower in the back-left corner; the cube could stand on it, but higher
    obs = _scene(H, [_box(3, 3, 0.03)], _cfg())
    # floor positions: left-most x = 0 lets y go up to 6; back-first would give (3, 9)
    assert _pick(BLBF(), obs) == (0, 0, (0, 6), 0.0)


def test_blbf__height_tolerance_band():
    H = np.zeros((12, 12), np.float32)
    H[0:6] = 0.005  # a 5 mm plate over the left half
    cube = [_box(3, 3, 0.03)]
    obs = _scene(H, cube, _cfg())
    # default 1 cm band: the plate counts as bottom-most, so left-most wins
    _, _, cell, lz = _pick(BLBF(), obs)
    assert cell == (0, 9) and lz == pytest.approx(0.005)
    # a 1 mm band separates the plate from the floor: the left-most floor position
    _, _, cell, lz = _pick(BLBF(height_tol=0.001), obs)
    assert cell == (6, 9) and lz == 0.0
    H[0:6] = 0.015  # now above the 1 cm band even for the default tolerance
    _, _, cell, lz = _pick(BLBF(), _scene(H, cube, _cfg()))
    assert cell == (6, 9) and lz == 0.0


def test_blbf__exact_band_multiple_is_not_rounded_into_lower_band():
    # float32(0.06) = 0.0599999987: without slack it fell into the 5-6 cm band with 0.05, and
    # BLBF put the cube 1 cm higher on the left instead of on the lower right half.
    H = np.full((12, 12), 0.05, np.float32)
    H[0:6] = 0.06
    _, _, cell, lz = _pick(BLBF(), _scene(H, [_box(3, 3, 0.03)], _cfg()))
    assert cell == (6, 9) and lz == pytest.approx(0.05)


# ----------------------------------------------------------------------------- HM
@pytest.mark.parametrize("action_set", ["complete", "candidates"])
def test_hm__fills_exact_hole_rather_than_stacking(action_set):
    H = np.full((12, 12), 0.05, np.float32)
    H[::2] = 0.06  # a rough top (ridges every other row): stacking on it leaves 1 cm voids
    H[4:8, 4:8] = 0.0  # a 4 x 4 hole, 5-6 cm deep: the 4 x 4 x 6 cm cube fits exactly
    obs = _scene(H, [_box(4, 4, 0.06)], _cfg(), action_set)
    assert _pick(HeightmapMin(), obs)[2:] == ((4, 4), 0.0)
    c = obs.candidates
    inc = heightmap_increase(obs.heightmap, obs.items[0].maps, c)
    hole = c.mask & (c.cell[:, 0] == 4) & (c.cell[:, 1] == 4)
    assert inc[hole].min() == pytest.approx(16 * 0.06, abs=1e-5)
    # stacking costs at least 8 void cells x 1 cm more than the object's own 16 x 6 cm
    assert inc[c.mask & ~hole].min() >= 16 * 0.06 + 8 * 0.01 - 1e-5


def test_hm__prefers_flat_support_over_lower_rough_spot():
    H = np.zeros((12, 12), np.float32)
    H[0:6] = 0.05  # flat platform on the left
    H[6:, ::2] = 0.03  # 3 cm ridges on the right: lower landing, but voids under the object
    obs = _scene(H, [_box(4, 4, 0.04)], _cfg())
    _, rot, cell, lz = _pick(HeightmapMin(), obs)
    assert (rot, cell) == (0, (0, 0)) and lz == pytest.approx(0.05)
    assert _pick(MTPE(), obs)[3] == pytest.approx(0.03)  # MTPE only looks at the height


@pytest.mark.parametrize("seed", range(4))
def test_heightmap_increase__equals_brute_force_map_sum_difference(seed):
    rng = np.random.default_rng(seed)
    H = (rng.random((12, 12)) * 0.08).astype(np.float32)
    H[rng.random((12, 12)) < 0.3] = 0.0
    meshes = [_box(*rng.integers(2, 5, 2), 0.01 + 0.04 * rng.random()),
              trimesh.creation.cone(0.03, 0.05), trimesh.creation.capsule(0.03, 0.015)]
    cfg = _cfg(dtheta=math.pi / 4)
    for action_set in ("complete", "candidates"):
        obs = _scene(H, meshes, cfg, action_set)
        for slot, c in enumerate(obs.candidates_per_item):
            maps = obs.items[slot].maps
            inc = heightmap_increase(obs.heightmap, maps, c)
            assert np.all(np.isinf(inc[~c.mask]))
            rows = rng.choice(np.flatnonzero(c.mask), size=min(15, int(c.mask.sum())), replace=False)
            for row in rows:
                m = maps[int(c.rot_index[row])]
                x, y = (int(v) for v in c.cell[row])
                new = H.astype(np.float64)
                w, l = m.shape
                top = float(c.actions[row, 3]) + m.top.astype(np.float64)
                new[x:x + w, y:y + l] = np.maximum(new[x:x + w, y:y + l], top)
                assert inc[row] == pytest.approx(new.sum() - H.astype(np.float64).sum(), abs=1e-9)
                assert inc[row] > 0


# ----------------------------------------------------------------------------- MTPE
def test_mtpe__picks_lowest_centre_of_mass():
    H = np.full((12, 12), 0.04, np.float32)
    H[8:10, 2:4] = 0.01  # the one 2 x 2 pit
    assert _pick(MTPE(), _scene(H, [_box(2, 2, 0.02)], _cfg()))[2:] == ((8, 2), pytest.approx(0.01))


def test_mtpe__compares_centre_of_mass_across_buffer_slots():
    H = np.full((12, 12), 0.03, np.float32)
    H[5:7, 5:7] = 0.0  # a pit only the thin tower fits
    tower, slab = _box(2, 2, 0.12), _box(8, 8, 0.02)  # com 6 cm at lz 0 vs com 1 cm at lz 3 cm
    obs = _scene(H, [tower, slab], _cfg())
    assert [it.com_z for it in obs.items] == pytest.approx([0.06, 0.01])
    slot, _, _, lz = _pick(MTPE(), obs)
    assert slot == 1 and lz == pytest.approx(0.03)  # 0.04 < 0.06 despite the higher landing
    # com_z comes from the observation: a tower with its mass at 2 cm now wins (0.02 < 0.04)
    obs2 = _scene(H, [tower, slab], _cfg(), com_z=[0.02, 0.01])
    assert _pick(MTPE(), obs2)[:3] == (0, 0, (5, 5))


# ----------------------------------------------------------------------------- FF
def _brute_first_fit(H, maps, cfg):
    """First feasible (rot, x, y) scanning rotation, then x, then y, from scratch."""
    nx, ny = H.shape
    for r, m in enumerate(maps):
        w, l = m.shape
        for x in range(nx - w + 1):
            for y in range(ny - l + 1):
                if _brute_lz(H, m.bottom, x, y) + m.height <= cfg.container.sz + cfg.bounds_tol_m + 1e-6:
                    return r, (x, y)
    return None


def test_ff__first_position_in_scan_order():
    H = np.zeros((12, 12), np.float32)
    H[0:3, 0:5] = 0.19  # too tall to stand on: the first y at x = 0 that clears it is 5
    assert _pick(FirstFit(), _scene(H, [_box(2, 2, 0.02)], _cfg()))[1:3] == (0, (0, 5))
    # a 8 x 3 box only fits a 6-wide bin upright: rotation 1 is the first that fits at all
    thin = _scene(np.zeros((6, 12)), [_box(8, 3, 0.02)], _cfg(nx=6))
    assert _pick(FirstFit(), thin)[1:3] == (1, (0, 0))


@pytest.mark.parametrize("seed", range(5))
def test_ff__matches_brute_force_scan(seed):
    rng = np.random.default_rng(100 + seed)
    H = _random_heightmap(rng, zmax=0.19)
    H[: rng.integers(1, 8), : rng.integers(1, 8)] = 0.19  # block the scan's start
    cfg = _cfg()
    mesh = _box(*rng.integers(2, 6, 2), 0.02 + 0.02 * rng.random())
    obs = _scene(H, [mesh], cfg)
    expect = _brute_first_fit(obs.heightmap, obs.items[0].maps, cfg)
    assert expect is not None
    assert _pick(FirstFit(), obs)[1:3] == expect
    # on the candidate set: the first candidate row in the same (rot, x, y) order
    cobs = _scene(H, [mesh], cfg, "candidates")
    c = cobs.candidates
    v = np.flatnonzero(c.mask)
    first = min(v, key=lambda i: (int(c.rot_index[i]), int(c.cell[i, 0]), int(c.cell[i, 1])))
    assert FirstFit(action_set="candidates").select(cobs) == (0, int(first))


# ----------------------------------------------------------------------------- random
def _small_scene(action_set, n_candidates=50):
    H = np.zeros((8, 8), np.float32)
    H[2:4, 3:7] = 0.04
    return _scene(H, [_box(3, 2, 0.03)], _cfg(nx=8, ny=8, n_candidates=n_candidates), action_set)


@pytest.mark.parametrize("action_set", ["complete", "candidates"])
def test_random__valid_seeded_and_uniform(action_set):
    obs = _small_scene(action_set)
    m = RandomMethod(action_set=action_set)
    valid = np.flatnonzero(obs.candidates.mask)
    assert 8 <= len(valid) < len(obs.candidates.mask) or action_set == "complete"

    def draws(seed, n):
        m.reset(seed)
        return [m.select(obs) for _ in range(n)]

    a = draws(5, 40 * len(valid))
    assert all(s == 0 and obs.candidates.mask[r] for s, r in a)
    assert draws(5, 50) == a[:50]
    assert draws(6, 50) != a[:50]
    counts = np.bincount([r for _, r in a], minlength=len(obs.candidates.mask))[valid]
    assert chisquare(counts).pvalue > 1e-3
    assert counts.min() > 0


def test_random__slot_uniform_over_live_slots():
    H = np.zeros((8, 8), np.float32)
    meshes = [_box(2, 2, 0.02), _box(9, 9, 0.02), _box(3, 3, 0.02)]  # slot 1 never fits
    obs = _scene(H, meshes, _cfg(nx=8, ny=8))
    m = RandomMethod()
    m.reset(0)
    picks = [m.select(obs) for _ in range(2000)]
    slots = np.bincount([s for s, _ in picks], minlength=3)
    assert slots[1] == 0 and chisquare(slots[[0, 2]]).pvalue > 1e-3
    assert all(obs.candidates_per_item[s].mask[r] for s, r in picks)


# ----------------------------------------------------------------------------- contract
_EXPECTED = {"random", "random-candidate", "ff", "ff-candidates", "mtpe", "mtpe-candidates",
             "hm", "hm-candidates", "blbf", "blbf-candidates"}


#: what a per-dataset method sees of the dataset here: its name selects the tuned surface weights
_BLOCKOUT = SimpleNamespace(name="blockout")


def _registered():
    # the learned methods (packbench.learned.policy) need weights; tests/learned covers them
    specs = [s for s in methods if not str(s.entry_point).startswith("packbench.learned.")]
    assert _EXPECTED <= {s.name for s in specs}
    return specs


def _random_scenes(action_set, k):
    rng = np.random.default_rng(7)
    cfg = _cfg(sz=0.15)
    for _ in range(3):
        meshes = [_box(*rng.integers(2, 6, 2), 0.02 + 0.03 * rng.random()) for _ in range(k)]
        yield _scene(_random_heightmap(rng, zmax=0.10), meshes, cfg, action_set)


@pytest.mark.parametrize("k", [1, 3])
def test_registered_methods__valid_and_deterministic(k):
    for spec in _registered():
        first = methods.make(spec.id, dataset=_BLOCKOUT)
        assert first.action_set in ("complete", "candidates")
        runs = []
        for method in (first, methods.make(spec.id, dataset=_BLOCKOUT)):
            method.reset(seed=11)
            picks = []
            for obs in _random_scenes(method.action_set, k):
                slot, row = method.select(obs)
                c = obs.candidates_per_item[slot]
                assert 0 <= slot < k and 0 <= row < len(c.mask) and c.mask[row], spec.id
                picks.append((slot, row))
            runs.append(picks)
        assert runs[0] == runs[1], spec.id


@pytest.mark.parametrize("k", [1, 2])
def test_registered_methods__row_minus_one_when_nothing_fits(k):
    cfg = _cfg(nx=6, ny=6)
    for spec in _registered():
        method = methods.make(spec.id, dataset=_BLOCKOUT)
        method.reset(seed=0)
        obs = _scene(np.zeros((6, 6)), [_box(7, 7, 0.02)] * k, cfg, method.action_set)
        slot, row = method.select(obs)
        assert row == -1 and 0 <= slot < k, spec.id
