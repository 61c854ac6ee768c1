"""Action spaces of the ablations (packbench/env/action_spaces.py): rows of each space on a
hand-made heightmap, their truncation, the heuristic rows, and the refusals."""

import math

import numpy as np
import pytest
import trimesh

from packbench.config import ConfigError, EnvConfig, with_overrides
from packbench.env.action_spaces import action_rows, check_action_set
from packbench.env.candidates import generate_candidates, grid_positions, landing_heights_at
from packbench.env.heightmap import object_maps
from packbench.types import Container, ItemInfo, Observation

DH = 0.01
NX, NY = 10, 9
THETAS = np.array([0.0, math.pi / 2])


def _cfg(**kw):
    return EnvConfig(container=Container(NX * DH, NY * DH, 0.30), dtheta=math.pi / 2, **kw)


def _maps(w=2, l=3, h=0.05):
    box = trimesh.creation.box(extents=[w * DH, l * DH, h])
    return [object_maps(box.vertices, box.faces, None, float(t), DH) for t in THETAS]


def _heightmap():
    """A step, a pit and a tower: the tower (0.27 m) leaves no room for the 0.05 m box on it."""
    H = np.zeros((NX, NY), np.float32)
    H[:4, :] = 0.03
    H[5:7, 2:5] = 0.01
    H[8:, 6:] = 0.27
    return H


def _grid_lz(H, maps, cfg):
    """{(r, x, y): lz} of every feasible Δg-grid position, by brute force over the grid."""
    out = {}
    for r, m in enumerate(maps):
        xs, ys = grid_positions(NX, m.shape[0], cfg.dg), grid_positions(NY, m.shape[1], cfg.dg)
        lz = landing_heights_at(H, m.bottom, xs, ys)
        for a, x in enumerate(xs):
            for b, y in enumerate(ys):
                if lz[a, b] + m.height <= cfg.container.sz + cfg.bounds_tol_m:
                    out[(r, int(x), int(y))] = float(lz[a, b])
    return out


def _real(c):
    k = c.n_valid
    assert c.mask[:k].all() and not c.mask[k:].any()
    return [(int(r), int(x), int(y), float(z)) for r, (x, y), z in zip(c.rot_index[:k], c.cell[:k], c.actions[:k, 3])]


def test_action_rows__inline_gives_one_row_per_theta_and_lx_at_the_lowest_lz():
    cfg, maps, H = _cfg(action_space="inline"), _maps(), _heightmap()
    grid = _grid_lz(H, maps, cfg)
    c = action_rows("inline", H, maps, THETAS, cfg)
    rows = _real(c)
    expect = {}
    for (r, x, y), z in sorted(grid.items()):  # ascending y: the first minimum is the smallest ly
        if (r, x) not in expect or z < expect[(r, x)][1]:
            expect[(r, x)] = (y, z)
    assert len(rows) == len(expect) == len({(r, x) for r, x, _, _ in rows})
    for r, x, y, z in rows:
        assert (y, pytest.approx(z)) == expect[(r, x)]
    assert [z for *_, z in rows] == sorted(z for *_, z in rows)  # sorted by lz like the candidates
    assert c.actions.shape == (cfg.n_candidates, 4) and c.n_generated == len(rows)


def test_action_rows__inline_drops_an_lx_with_no_feasible_ly():
    cfg, maps = _cfg(), _maps()
    H = np.zeros((NX, NY), np.float32)
    H[8:, :] = 0.27  # nothing fits over the last two columns
    xs = {x for r, x, _, _ in _real(action_rows("inline", H, maps, THETAS, cfg)) if r == 0}
    assert max(xs) + maps[0].shape[0] <= 8 and 8 - maps[0].shape[0] in xs


def test_action_rows__orientation_gives_one_row_per_theta_at_its_lowest_lz():
    cfg, maps, H = _cfg(), _maps(), _heightmap()
    grid = _grid_lz(H, maps, cfg)
    c = action_rows("orientation", H, maps, THETAS, cfg)
    rows = _real(c)
    assert sorted(r for r, *_ in rows) == [0, 1]
    for k, (r, x, y, z) in enumerate(rows):
        best = min((v, key) for key, v in grid.items() if key[0] == r)  # lowest lz, then smallest x, y
        assert (r, x, y) == best[1] and z == pytest.approx(best[0])
        assert c.actions[k, 0] == pytest.approx(THETAS[r])
        assert tuple(c.actions[k, 1:3]) == pytest.approx((x * DH, y * DH))


def test_action_rows__complete_is_every_grid_position_and_keeps_the_lowest_n_recording_the_count():
    maps, H = _maps(), _heightmap()
    grid = _grid_lz(H, maps, _cfg())
    full = _real(action_rows("complete", H, maps, THETAS, _cfg()))
    assert {(r, x, y) for r, x, y, _ in full} == set(grid)
    cut = action_rows("complete", H, maps, THETAS, _cfg(n_candidates=7))
    assert cut.n_valid == 7 and cut.n_generated == len(grid) > 7
    assert _real(cut) == full[:7]  # the truncation keeps the first rows by lz, as the candidates'


def test_action_rows__candidates_are_the_candidate_set():
    cfg, maps, H = _cfg(), _maps(), _heightmap()
    a, b = action_rows("candidates", H, maps, THETAS, cfg), generate_candidates(H, maps, THETAS, cfg)
    assert np.array_equal(a.actions, b.actions) and np.array_equal(a.mask, b.mask)


def test_action_rows__heuristics_gives_each_heuristics_placement_in_order():
    from packbench.baselines.heuristics import BLBF, MTPE, FirstFit, HeightmapMin

    cfg, maps, H = _cfg(), _maps(), _heightmap()
    com_z = 0.025
    c = action_rows("heuristics", H, maps, THETAS, cfg, com_z=com_z)
    assert c.labels == ("ff", "mtpe", "hm", "blbf") and c.n_valid == 4 and c.actions.shape[0] == cfg.n_candidates
    cands = generate_candidates(H, maps, THETAS, cfg)
    obs = Observation(heightmap=H, points=np.zeros((0, 3), np.float32), candidates=cands,
                      container=cfg.container, dh=DH, buffer=(), candidates_per_item=(cands,),
                      items=(ItemInfo(tuple(maps), com_z, 1e-4),))
    for k, method in enumerate((FirstFit, MTPE, HeightmapMin, BLBF)):
        _, row = method(action_set="candidates").select(obs)
        assert np.array_equal(c.actions[k], cands.actions[row]), c.labels[k]
        assert tuple(c.cell[k]) == tuple(cands.cell[row]) and c.rot_index[k] == cands.rot_index[row]
    # FF (the first position in scan order) differs from the lowest placements here: the rows are each rule's own
    assert not np.array_equal(c.actions[0], c.actions[2])


def test_action_rows__heuristics_has_no_row_when_nothing_fits():
    cfg, maps = _cfg(), _maps()
    c = action_rows("heuristics", np.full((NX, NY), 0.29, np.float32), maps, THETAS, cfg)
    assert c.n_valid == 0 and not c.mask.any() and c.labels == ()


def test_env_config__action_space_is_one_of_the_known_spaces():
    assert EnvConfig().action_space == "candidates"
    assert with_overrides(EnvConfig(), {"action_space": "inline"}).action_space == "inline"
    with pytest.raises(ConfigError, match="action_space"):
        EnvConfig(action_space="everything")
    with pytest.raises(ConfigError, match="action_space"):
        with_overrides(EnvConfig(), {"action_space": "everything"})


def test_check_action_set__refuses_an_own_scan_method_outside_the_candidates_space():
    check_action_set("hm", "complete", _cfg())
    check_action_set("hm-candidates", "candidates", _cfg(action_space="inline"))
    with pytest.raises(ValueError, match="'hm' scans the resolution-complete set itself.*'inline'"):
        check_action_set("hm", "complete", _cfg(action_space="inline"))
    with pytest.raises(ValueError, match="action_set must be one of"):
        check_action_set("odd", "everything", _cfg())


def test_packing_core__observes_the_rows_of_its_action_space_and_refuses_an_own_scan(blockout_dataset):
    from packbench.datasets.sequences import generate_sequences
    from packbench.env.factory import make_core, make_generator

    core = make_core(blockout_dataset, {"action_space": "inline", "sim": {"mode": "kinematic"}})
    try:
        core.reset(generate_sequences(make_generator(blockout_dataset)[0], 1, 0, "test")[0], seed=0)
        obs = core.observe("candidates", with_points=False)
        item = obs.buffer[0]
        want = action_rows("inline", obs.heightmap, core.object_maps(item), core.thetas, core.cfg)
        assert np.array_equal(obs.candidates.actions, want.actions) and obs.candidates.n_valid == want.n_valid
        with pytest.raises(ValueError, match="scans the resolution-complete set itself.*'inline'"):
            core.observe("complete", with_points=False)
    finally:
        core.close()
