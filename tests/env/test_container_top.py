"""The container's one tolerance: exactly fitting layers are reachable, and the fall-out rule."""

import math

import numpy as np
import pytest

from packbench.build.prepare import prepare_dataset
from packbench.build.procedural import blockout_pieces
from packbench.config import EnvConfig, SimConfig
from packbench.datasets.store import load_dataset
from packbench.types import Item, ItemSequence


def _cubes(tmp_path, cube: float):
    from packbench.config import PrepareConfig

    mono = [s for s in blockout_pieces(cube) if s.name == "monocube"]
    out = tmp_path / f"cubes-{cube}"
    prepare_dataset(mono, out, PrepareConfig(), name="cubes", workers=0, progress=False)
    return load_dataset(out)


def _play(ds, cfg: EnvConfig, n: int):
    from packbench.baselines.heuristics import BLBF
    from packbench.bench.runner import run_episode
    from packbench.env.core import PackingCore

    core = PackingCore(ds, cfg)
    seq = ItemSequence(tuple(Item("monocube", 0, 0.0) for _ in range(n)))
    try:
        return run_episode(core, BLBF(action_set="candidates"), "blbf", seq, seed=0)
    finally:
        core.close()


@pytest.mark.slow
@pytest.mark.parametrize("cube", [0.06, 0.059])
def test_container_top__a_perfect_stack_of_125_cubes_reaches_five_layers_in_full_physics(tmp_path, cube):
    res = _play(_cubes(tmp_path, cube), EnvConfig(dtheta=math.pi / 2), 126)
    assert res.n_packed == 125, res.termination
    assert res.utility == pytest.approx(125 * cube**3 / (0.32 * 0.32 * 0.30))
    assert res.termination == "no_candidate"
    top = max(p.z for p in res.placements) + cube
    assert 5 * cube - 1e-3 < top <= 0.30 + EnvConfig().bounds_tol_m


def test_container_top__with_no_tolerance_the_fifth_layer_is_lost(tmp_path):
    """The reason for the tolerance: settled layers read a fraction of a mm high, so an exact
    top test refuses the fifth layer of 6 cm cubes (kinematic placement is exact, so physics
    is what makes the difference here)."""
    ds = _cubes(tmp_path, 0.06)
    exact = _play(ds, EnvConfig(dtheta=math.pi / 2, bounds_tol_m=0.0, sim=SimConfig(mode="partial")), 126)
    tolerant = _play(ds, EnvConfig(dtheta=math.pi / 2, sim=SimConfig(mode="partial")), 126)
    assert exact.n_packed < 125 <= tolerant.n_packed


def _tall(tmp_path):
    import manifold3d as m3d

    from packbench.build.procedural import shape_from_manifold
    from packbench.config import PrepareConfig

    box = m3d.Manifold.cube((0.05, 0.05, 0.05))
    shape = shape_from_manifold("cube5", box, generator="test", params={}, seed=None, category=None)
    out = tmp_path / "cube5"
    prepare_dataset([shape], out, PrepareConfig(), name="cube5", workers=0, progress=False)
    return load_dataset(out)


@pytest.mark.parametrize("rule", ["end", "discard"])
def test_core__an_object_that_leaves_the_bin_ends_the_episode_or_is_discarded(tmp_path, rule):
    """A cube released beyond the wall falls outside: ``end`` stops there, ``discard`` removes
    it, does not count it, and goes on."""
    from packbench.env.core import PackingCore

    ds = _tall(tmp_path)
    core = PackingCore(ds, EnvConfig(fallout=rule))
    core.reset(ItemSequence(tuple(Item("cube5", 0, 0.0) for _ in range(3))), seed=0)
    obs = core.observe("candidates")
    assert core.commit(0, int(np.flatnonzero(obs.candidates.mask)[0]), obs).reward > 0
    obs = core.observe("candidates")
    # move the second cube's body outside the bin after its placement: push it over the wall
    row = int(np.flatnonzero(obs.candidates.mask)[0])
    real_settle = core.sim.settle

    def settle_outside(body):
        core.sim._p.resetBasePositionAndOrientation(body, [0.0, -2.0, 0.3], [0, 0, 0, 1],
                                                    physicsClientId=core.sim._cid)
        return real_settle(body)

    core.sim.settle = settle_outside
    out = core.commit(0, row, obs)
    core.sim.settle = real_settle
    vol = ds.objects[0].volume / core.container.volume
    if rule == "end":
        assert out.terminated and out.reason == "out_of_bounds" and core.utility == pytest.approx(vol)
    else:
        assert not out.terminated and out.reward == 0.0 and core.state.n_discarded == 1
        assert core.utility == pytest.approx(vol) and len(core.state.placements) == 1
        obs = core.observe("candidates")
        core.commit(0, int(np.flatnonzero(obs.candidates.mask)[0]), obs)
        assert core.utility == pytest.approx(2 * vol) and core.state.reason == "sequence_end"
    core.close()
