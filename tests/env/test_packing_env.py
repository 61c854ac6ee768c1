from dataclasses import replace

import numpy as np
import pytest

from packbench.datasets.sequences import UniformGenerator, generate_sequences
from packbench.env.core import PackingCore
from packbench.env.factory import env_config_for
from packbench.types import Item, ItemSequence


@pytest.fixture(scope="module")
def core(blockout_dataset):
    c = PackingCore(blockout_dataset, env_config_for(blockout_dataset))
    yield c
    c.close()


def _seq(ds, n=3):
    return generate_sequences(UniformGenerator(ds.objects, ds.container), n, seed=5)


def test_env_config_for__blockout_uses_quarter_turns(blockout_dataset):
    cfg = env_config_for(blockout_dataset)
    assert cfg.dtheta == pytest.approx(np.pi / 2)
    assert cfg.container.size == pytest.approx((0.32, 0.32, 0.30))


def test_env_config_for__applies_every_recipe_hint_then_overrides(blockout_dataset, monkeypatch):
    from packbench.build.catalog import general_recipe
    from packbench.config import ConfigError

    hints = general_recipe().env_hints
    assert hints == {"dtheta": pytest.approx(np.pi / 4), "dg": 1}
    monkeypatch.setattr(type(blockout_dataset), "env_hints", property(lambda self: hints))
    cfg = env_config_for(blockout_dataset)
    assert (cfg.dg, cfg.dtheta) == (1, pytest.approx(np.pi / 4))
    assert env_config_for(blockout_dataset, {"dg": 2}).dg == 2  # the user's --set wins
    monkeypatch.setattr(type(blockout_dataset), "env_hints", property(lambda self: {"dgg": 1}))
    with pytest.raises(ConfigError, match="dgg"):
        env_config_for(blockout_dataset)


def test_core__cube_dropped_on_floor_stays_put(core, blockout_dataset):
    seq = ItemSequence((Item("monocube", 0, 0.0),) * 2)
    core.reset(seq, seed=0)
    obs = core.observe()
    row = int(np.flatnonzero(obs.candidates.mask)[0])
    out = core.commit(0, row, obs)
    assert not out.terminated and out.reward > 0
    T = core.sim.object_states()[0].transform
    cube = blockout_dataset.object("monocube").extents[0]  # 0.059 m cells
    # the cube's centre is half a cell above its FLB corner in x, y, z
    assert np.allclose(T[:3, 3], np.array([out.placement.x, out.placement.y, out.placement.z]) + cube / 2, atol=2e-3)
    assert core.heightmap.max() == pytest.approx(cube, abs=2e-3)
    assert core.utility == pytest.approx(cube**3 / (0.32 * 0.32 * 0.30))


def test_core__overhanging_placement_ends_episode(core):
    seq = ItemSequence((Item("i3", 0, 0.0),) * 2)
    core.reset(seq, seed=0)
    obs = core.observe()
    cands = obs.candidates
    # forge a candidate that overhangs the +x wall by half the piece
    bad = cands.actions.copy()
    size_x = obs.items[0].maps[int(cands.rot_index[0])].size[0]
    bad[0] = (bad[0, 0], 0.32 - size_x / 2, bad[0, 2], 0.0)
    forged = type(cands)(bad, cands.mask, cands.rot_index, cands.cell, cands.n_valid)
    obs2 = replace(obs, candidates=forged, candidates_per_item=(forged,))
    out = core.commit(0, 0, obs2)
    assert out.terminated and out.reason == "out_of_bounds" and out.reward == 0.0


def test_core__same_seed_same_episode(core, blockout_dataset):
    from packbench.baselines.heuristics import BLBF
    from packbench.bench.runner import run_episode

    seq = _seq(blockout_dataset, 1)[0]
    a = run_episode(core, BLBF(action_set="candidates"), "blbf", seq, seed=3)
    b = run_episode(core, BLBF(action_set="candidates"), "blbf", seq, seed=3)
    assert a.placements == b.placements and a.utility == b.utility
    assert 0 < a.utility <= 1
    packed = sum(blockout_dataset.object(p.object).volume for p in a.placements)
    assert a.utility == pytest.approx(packed / blockout_dataset.container.volume)


def test_core__placements_never_penetrate_heightfield(core, blockout_dataset):
    from packbench.baselines.heuristics import RandomMethod

    seq = _seq(blockout_dataset, 1)[0]
    core.reset(seq, seed=1)
    m = RandomMethod("candidates")
    m.reset(1)
    for _ in range(8):
        if core.state.done:
            break
        obs = core.observe()
        slot, row = m.select(obs)
        c = obs.candidates
        maps = obs.items[0].maps[int(c.rot_index[row])]
        i, j = c.cell[row]
        w, l = maps.shape
        under = obs.heightmap[i:i + w, j:j + l]
        cov = maps.covered
        assert np.all(c.actions[row, 3] + maps.bottom[cov] >= under[cov] - 1e-6)
        core.commit(slot, row, obs)


def test_core__modes_are_recorded_and_kinematic_is_exact(blockout_dataset):
    cfg = env_config_for(blockout_dataset, {"sim": {"mode": "kinematic"}})
    core = PackingCore(blockout_dataset, cfg)
    try:
        core.reset(ItemSequence((Item("square", 0, 0.0),) * 3), seed=0)
        obs = core.observe()
        row = int(np.flatnonzero(obs.candidates.mask)[0])
        out = core.commit(0, row, obs)
        T = core.sim.object_states()[0].transform
        maps = obs.items[0].maps[int(obs.candidates.rot_index[row])]
        expect = maps.transform.copy()
        expect[:3, 3] += obs.candidates.actions[row, 1:4]
        assert np.allclose(T, expect, atol=1e-6)
        assert not out.terminated
    finally:
        core.close()


def test_gym_env__passes_check_env(blockout_dataset):
    from gymnasium.utils.env_checker import check_env

    from packbench.env.packing_env import PackingEnv

    env = PackingEnv(blockout_dataset, sim={"mode": "kinematic"})
    check_env(env, skip_render_check=True)
    env.close()


def test_gym_env__buffered_spaces_and_step(blockout_dataset):
    from packbench.env.packing_env import PackingEnv

    env = PackingEnv(blockout_dataset, buffer_size=3, sim={"mode": "kinematic"})
    obs, info = env.reset(seed=0)
    assert obs["candidates"].shape == (3, 500, 4) and obs["mask"].shape == (3, 500)
    slot = int(np.flatnonzero(obs["mask"].any(axis=1))[0])
    row = int(np.flatnonzero(obs["mask"][slot])[0])
    obs, r, term, trunc, info = env.step((slot, row))
    assert r > 0 and not term and info["n_packed"] == 1
    frame = PackingEnv(blockout_dataset, render_mode="rgb_array", sim={"mode": "kinematic"})
    frame.reset(seed=0)
    img = frame.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    frame.close()
    env.close()


def test_gym_env__runs_in_vector_env(blockout_dataset):
    import gymnasium as gym

    envs = gym.vector.SyncVectorEnv([
        lambda: gym.make("packbench/Packing-v0", dataset=blockout_dataset, sim={"mode": "kinematic"})
        for _ in range(2)
    ])
    obs, _ = envs.reset(seed=[0, 1])
    actions = np.array([int(np.flatnonzero(m)[0]) for m in obs["mask"]])
    obs, r, term, trunc, _ = envs.step(actions)
    assert r.shape == (2,) and (r > 0).all()
    envs.close()


def _fresh_python(code: str) -> str:
    """Run ``code`` in a new interpreter on this checkout; its stdout (asserts it succeeded)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [repo, os.environ.get("PYTHONPATH")]))}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-1500:]
    return out.stdout


@pytest.mark.parametrize("first", ["import gymnasium as gym", "import packbench, gymnasium as gym"])
def test_gym_env__gymnasium_module_id_form_makes_the_env_in_either_import_order(first, blockout_dataset):
    """``gym.make("packbench:packbench/Packing-v0")``, Gymnasium's way to load a third-party env,
    with gymnasium imported before packbench and after it."""
    out = _fresh_python(
        f"{first}\n"
        f"env = gym.make('packbench:packbench/Packing-v0', dataset={str(blockout_dataset.root)!r}, "
        "sim={'mode': 'kinematic'})\n"
        "obs, _ = env.reset(seed=0)\nprint(type(env.unwrapped).__name__, int(obs['mask'].sum()) > 0)\n")
    assert out.split() == ["PackingEnv", "True"]


def test_packbench__import_registers_the_env_without_importing_gymnasium():
    out = _fresh_python("import sys, packbench\nassert 'gymnasium' not in sys.modules\n"
                        "import gymnasium\nprint(gymnasium.spec(packbench.GYM_ENV_ID).entry_point)")
    assert out.strip() == "packbench.env.packing_env:PackingEnv"


def test_core__utility_property(blockout_dataset):
    """Utility <= 1 and equals packed volume / bin volume, over random sequences and policies."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from packbench.baselines.heuristics import RandomMethod
    from packbench.bench.runner import run_episode

    core = PackingCore(blockout_dataset, env_config_for(blockout_dataset, {"sim": {"mode": "kinematic"}}))
    gen = UniformGenerator(blockout_dataset.objects, blockout_dataset.container)

    @settings(max_examples=8, deadline=None)
    @given(seed=st.integers(0, 2**31 - 1), action_set=st.sampled_from(["candidates", "complete"]))
    def check(seed, action_set):
        seq = generate_sequences(gen, 1, seed=seed)[0]
        r = run_episode(core, RandomMethod(action_set), "random", seq, seed=seed)
        packed = sum(blockout_dataset.object(p.object).volume for p in r.placements)
        assert 0.0 <= r.utility <= 1.0
        assert r.utility == pytest.approx(packed / blockout_dataset.container.volume)
        assert r.n_packed == len(r.placements)

    try:
        check()
    finally:
        core.close()


def test_core_observe__gives_one_typed_item_info_per_buffer_slot(blockout_dataset):
    from packbench.types import ItemInfo

    cfg = env_config_for(blockout_dataset, {"sim": {"mode": "kinematic"}, "buffer_size": 2})
    core = PackingCore(blockout_dataset, cfg)
    try:
        core.reset(ItemSequence((Item("square", 0, 0.0), Item("l4", 1, 0.0))), seed=0)
        obs = core.observe("candidates", with_points=False)
        assert len(obs.items) == len(obs.candidates_per_item) == 2
        for item, info in zip(obs.buffer, obs.items):
            obj = blockout_dataset.object(item.object)
            assert isinstance(info, ItemInfo) and len(info.maps) == len(core.thetas)
            assert info.com_z == obj.poses[item.pose].transform[2, 3] and info.volume == obj.volume
        assert obs.container == cfg.container and obs.dh == cfg.dh and obs.candidate_seconds > 0
    finally:
        core.close()


def test_run_episode__records_candidate_counts_per_decision(blockout_dataset):
    from packbench.baselines.heuristics import BLBF
    from packbench.bench.runner import run_episode

    core = PackingCore(blockout_dataset, env_config_for(blockout_dataset, {"n_candidates": 3}))
    try:
        r = run_episode(core, BLBF(action_set="candidates"), "blbf", _seq(blockout_dataset, 1)[0], seed=3)
    finally:
        core.close()
    assert len(r.candidate_counts) >= r.n_packed > 0
    assert all(0 < k <= 3 and k <= g for k, g in r.candidate_counts)
    assert any(k < g for k, g in r.candidate_counts)  # some decision had more than n_candidates
