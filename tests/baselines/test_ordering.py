"""Buffered ordering policies π_s: LFSS, random order, joint scoring, composition.

See docs/method/policies.md and heuristics.md.
"""

import math
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from scipy.stats import chisquare

from packbench.baselines.heuristics import BLBF, MTPE, FirstFit, HeightmapMin, RandomMethod, heightmap_increase
from packbench.baselines.ordering import LFSS, JointOrder, RandomOrder, make_order
from packbench.config import EnvConfig
from packbench.env.candidates import generate_candidates, resolution_complete
from packbench.env.heightmap import object_maps, rotation_grid
from packbench.registry import methods
from packbench.types import Container, Item, ItemInfo, Observation

DH = 0.01


def _cfg(nx=12, ny=12, sz=0.20):
    return EnvConfig(container=Container(nx * DH, ny * DH, sz), dtheta=math.pi / 2)


def _box(w, l, h):
    """A box of w x l cells (DH each) and height h metres."""
    return trimesh.creation.box(extents=[w * DH, l * DH, h])


def _scene(H, meshes, cfg=None, action_set="complete"):
    """An Observation as PackingCore.observe builds it, one candidate set per buffer slot."""
    cfg = cfg or _cfg(*np.shape(H))
    H = np.asarray(H, dtype=np.float32)
    thetas = rotation_grid(cfg.dtheta)
    maps = [[object_maps(m.vertices, m.faces, None, float(t), DH) for t in thetas] for m in meshes]
    fn = resolution_complete if action_set == "complete" else generate_candidates
    cands = tuple(fn(H, mp, thetas, cfg) for mp in maps)
    items = tuple(ItemInfo(tuple(mp), float(m.center_mass[2] - m.bounds[0, 2]), float(m.volume))
                  for mp, m in zip(maps, meshes))
    return Observation(heightmap=H, points=np.zeros((0, 3), np.float32), candidates=cands[0],
                       container=cfg.container, dh=DH, buffer=tuple(Item(f"obj{k}", 0) for k in range(len(meshes))),
                       candidates_per_item=cands, items=items)


def _single(obs, slot):
    """The same scene with only buffer slot ``slot`` (K = 1)."""
    c = obs.candidates_per_item[slot]
    return replace(obs, candidates=c, buffer=(obs.buffer[slot],), candidates_per_item=(c,), points_per_item=(),
                   items=(obs.items[slot],))


_FLOOR = np.zeros((8, 8), np.float32)


# ----------------------------------------------------------------------------- LFSS
def test_lfss__picks_largest_volume_slot():
    obs = _scene(_FLOOR, [_box(2, 2, 0.02), _box(4, 3, 0.03), _box(3, 3, 0.03), _box(1, 1, 0.01)])
    assert LFSS().choose(obs) == 1  # 36 cm^3 beats 27, 8 and 1


def test_lfss__equal_volumes_go_to_earlier_slot():
    # the same largest object in slots 1 and 3 (an exact tie): the earlier arrival
    big = _box(4, 3, 0.03)
    obs = _scene(_FLOOR, [_box(2, 2, 0.02), big, _box(3, 3, 0.03), big])
    assert obs.items[1].volume == obs.items[3].volume
    assert LFSS().choose(obs) == 1
    # equal up to float noise: trimesh gives 3.6e-05 for 4x3x3 cells, 3.5999999999999994e-05 for
    # 3x4x3; like BlockOut's square vs L4, that must not beat arrival order
    near = _scene(_FLOOR, [_box(2, 2, 0.02), _box(3, 4, 0.03), _box(4, 3, 0.03)])
    assert near.items[1].volume < near.items[2].volume == pytest.approx(near.items[1].volume)
    assert LFSS().choose(near) == 1


def test_lfss__skips_slot_without_feasible_candidate():
    # the largest object (9 x 9 cells) cannot enter the 8 x 8 bin; the next largest is slot 0
    obs = _scene(_FLOOR, [_box(4, 4, 0.03), _box(9, 9, 0.05), _box(2, 2, 0.02)])
    assert not obs.candidates_per_item[1].mask.any()
    assert LFSS().choose(obs) == 0
    none_fit = _scene(_FLOOR, [_box(9, 9, 0.02), _box(9, 10, 0.02)])
    assert LFSS().choose(none_fit) == 0


def test_lfss__composed_with_placement_methods_places_the_lfss_slot():
    H = np.zeros((8, 8), np.float32)
    H[0:2, 6:8] = 0.02
    meshes = [_box(2, 2, 0.02), _box(3, 4, 0.04), _box(3, 3, 0.03)]
    for action_set in ("complete", "candidates"):
        obs = _scene(H, meshes, action_set=action_set)
        for mid in ("blbf-v0", "mtpe-v0", "hm-v0", "ff-v0", "random-v0"):
            method = methods.make(mid, action_set=action_set, order=make_order("lfss"))
            method.reset(3)
            slot, row = method.select(obs)
            # the row is the placement method's own choice for that object alone
            alone = methods.make(mid, action_set=action_set)
            alone.reset(3)
            assert (slot, row) == (1, alone.select(_single(obs, 1))[1]), (mid, action_set)


# ----------------------------------------------------------------------------- random order
def test_random_order__uniform_over_live_slots_and_seeded():
    obs = _scene(_FLOOR, [_box(2, 2, 0.02), _box(9, 9, 0.02), _box(3, 3, 0.02), _box(4, 2, 0.02)])
    order = RandomOrder()

    def draws(seed, n):
        order.reset(seed)
        return [order.choose(obs) for _ in range(n)]

    picks = draws(1, 3000)
    counts = np.bincount(picks, minlength=4)
    assert counts[1] == 0  # the slot that cannot be placed is never picked
    assert chisquare(counts[[0, 2, 3]]).pvalue > 1e-3
    assert draws(1, 60) == picks[:60]
    assert draws(2, 60) != picks[:60]
    dead = _scene(_FLOOR, [_box(9, 9, 0.02)] * 2)
    assert RandomOrder().choose(dead) == 0


def test_random_order__composed_method_places_drawn_slot():
    obs = _scene(_FLOOR, [_box(2, 2, 0.02), _box(3, 3, 0.03), _box(9, 9, 0.02)])
    method = methods.make("blbf-v0", order=make_order("random"))
    method.reset(4)
    slots = [method.select(obs)[0] for _ in range(200)]
    assert set(slots) == {0, 1}


# ----------------------------------------------------------------------------- joint
def test_joint__blbf_compares_left_and_back_across_slots():
    # A 2x2 nook in the front-left corner of a tall left wall: only the small cube reaches x = 0
    # on the floor; the large cube's best floor spot is x = 2. Both are in the lowest band, so
    # "left-most" must decide between the slots (not "earlier slot").
    H = np.zeros((12, 12), np.float32)
    H[0:2, :] = 0.15
    H[0:2, 0:2] = 0.0
    obs = _scene(H, [_box(4, 4, 0.04), _box(2, 2, 0.02)])
    for order in (None, JointOrder()):
        slot, row = BLBF(order=order).select(obs)
        c = obs.candidates_per_item[slot]
        assert slot == 1 and tuple(c.cell[row]) == (0, 0)


def test_joint__each_method_picks_its_best_slot():
    H = np.full((12, 12), 0.03, np.float32)
    H[5:7, 5:7] = 0.0
    tower, slab = _box(2, 2, 0.12), _box(8, 8, 0.02)
    obs = _scene(H, [tower, slab])
    # MTPE: slab com 0.03 + 0.01 < tower com 0 + 0.06
    assert MTPE(order=make_order("joint")).select(obs)[0] == 1
    # HM (m x cells): the tower in the pit adds 4 x 12 cm = 0.48; the 8-wide slab always spans
    # the pit, so it adds 64 x 2 cm plus the 4 x 3 cm void it covers = 1.40
    inc = [heightmap_increase(obs.heightmap, obs.items[k].maps, c).min()
           for k, c in enumerate(obs.candidates_per_item)]
    assert inc == pytest.approx([0.48, 1.40], abs=1e-5)
    assert HeightmapMin().select(obs)[0] == 0
    # FF: a 19 cm post in the front-left corner; only a 5 mm slab may stand on it at (0, 0), the
    # tower's first fit is (0, 2): the slab's placement comes first in the scan
    H[0:2, 0:2] = 0.19
    obs2 = _scene(H, [tower, _box(8, 8, 0.005)])
    slot, row = FirstFit().select(obs2)
    assert slot == 1 and tuple(obs2.candidates_per_item[1].cell[row]) == (0, 0)
    assert tuple(obs2.candidates_per_item[0].cell[FirstFit().select(_single(obs2, 0))[1]]) == (0, 2)


def test_joint__random_method_slot_is_none_for_joint_order():
    obs = _scene(_FLOOR, [_box(2, 2, 0.02), _box(3, 3, 0.03)])
    m = RandomMethod(order=JointOrder())
    m.reset(0)
    assert {m.select(obs)[0] for _ in range(100)} == {0, 1}


# ----------------------------------------------------------------------------- make_order
def test_make_order__names_and_unknown():
    assert make_order(None) is None
    assert isinstance(make_order("lfss"), LFSS)
    assert isinstance(make_order("random"), RandomOrder)
    assert make_order("joint").choose(_scene(_FLOOR, [_box(2, 2, 0.02)] * 2)) is None
    with pytest.raises(ValueError, match="unknown order 'largest'.*joint, lfss, random"):
        make_order("largest")
