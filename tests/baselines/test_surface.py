"""The tuned surface evaluation: features in closed form, HM as a special case, tuning."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from packbench.baselines.heuristics import HeightmapMin, heightmap_increase
from packbench.baselines.surface import FEATURES, SurfaceEval, SurfaceWeights, _dead_space, _wells, surface_features
from packbench.types import Item, ItemSequence

HM_ONLY = tuple(1.0 if f == "hm" else 0.0 for f in FEATURES)


@pytest.fixture()
def core(blockout_dataset):
    from packbench.env.core import PackingCore
    from packbench.env.factory import env_config_for

    c = PackingCore(blockout_dataset, env_config_for(blockout_dataset, {"sim": {"mode": "kinematic"}}))
    yield c
    c.close()


def _obs_after(core, items):
    """Observation of the last item after placing the others bottom-left (BLBF)."""
    from packbench.baselines.heuristics import BLBF

    core.reset(ItemSequence(tuple(Item(o, p, 0.0) for o, p in items)), seed=0)
    blbf = BLBF(action_set="candidates")
    for _ in items[:-1]:
        obs = core.observe("candidates", with_points=False)
        core.commit(*blbf.select(obs), obs)
    return core.observe("candidates", with_points=False)


def test_surface__hm_weights_choose_exactly_what_hm_chooses(core):
    obs = _obs_after(core, [("l4", 0), ("square", 0), ("t4", 0), ("z4", 1)])
    c, maps = obs.candidates, obs.items[0].maps
    f = surface_features(obs.heightmap, maps, c, obs.container, obs.dh, 5)
    cell_vol = obs.dh ** 2 / obs.container.volume
    assert np.allclose(f[c.mask, 0], heightmap_increase(obs.heightmap, maps, c)[c.mask] * cell_vol)
    assert np.isnan(f[~c.mask]).all()
    assert SurfaceEval(SurfaceWeights(HM_ONLY, 5)).select(obs) == HeightmapMin(action_set="candidates").select(obs)


def test_surface__contact_is_the_share_of_side_area_against_walls_or_columns(core):
    obs = _obs_after(core, [("monocube", 0)])
    c = obs.candidates
    f = surface_features(obs.heightmap, obs.items[0].maps, c, obs.container, obs.dh, 5)
    corner = c.mask & (c.cell[:, 0] == 0) & (c.cell[:, 1] == 0)
    assert corner.any() and np.allclose(f[corner, FEATURES.index("contact")], 0.5)  # two of four sides
    assert np.allclose(f[corner, FEATURES.index("landing")], 0.0)
    assert np.allclose(f[corner, FEATURES.index("buried")], 0.0)


def test_surface__dead_space_and_wells_in_closed_form():
    H = np.full((1, 8, 8), 0.1)
    H[0, 3:5, :] = 0.0  # a trench 2 cells wide, 0.1 deep, across the bin
    assert _dead_space(H, 3, 0.3)[0] == pytest.approx(16 * 0.1)  # nothing 3 cells wide gets in
    assert _dead_space(H, 2, 0.3)[0] == pytest.approx(0.0)  # a 2-cell object fills it
    P = np.full((1, 5, 5), 0.2)
    P[0, 2, 2] = 0.05
    assert _wells(P)[0] == pytest.approx(0.15) and _wells(np.zeros((1, 4, 4)))[0] == 0.0


def test_surface_weights__round_trip_identity_and_bad_files(tmp_path):
    w = SurfaceWeights(tuple(range(len(FEATURES))), 4, "blockout", {"note": "x"})
    path = tmp_path / "w.json"
    path.write_text(json.dumps(w.to_json()))
    back = SurfaceWeights.read(path)
    assert back.weights == w.weights and back.reach == 4 and back.identity() == w.identity()
    assert SurfaceWeights(HM_ONLY, 4).identity() != w.identity()
    path.write_text(json.dumps({**w.to_json(), "features": ["hm"]}))
    with pytest.raises(ValueError, match="features"):
        SurfaceWeights.read(path)
    with pytest.raises(ValueError, match="need 8 finite weights"):
        SurfaceWeights((1.0,), 4)


def test_surface__a_dataset_without_tuned_weights_is_refused():
    from packbench.registry import methods

    with pytest.raises(ValueError, match="packbench tune --dataset nowhere"):
        methods.make("surface-candidates", dataset=SimpleNamespace(name="nowhere"))


def test_tune_surface__writes_weights_resumes_and_refuses_other_settings(blockout_dataset, tmp_path):
    from packbench.bench.tune import TuneConfig, tune_surface
    from packbench.config import ConfigError

    cfg = TuneConfig(dataset=str(blockout_dataset.root), population=3, iterations=2, episodes=1, workers=0)
    out = tmp_path / "surface-blockout.json"
    lines = []
    first = tune_surface(cfg, out, log=lines.append)
    assert len(first["meta"]["history"]) == 2 and len(lines) == 2 and first["reach"] == 5
    w = SurfaceWeights.read(out)
    assert np.isfinite(w.weights).all() and w.dataset == "blockout"
    again = tune_surface(cfg, out, log=lines.append)  # the state says: done
    assert again["weights"] == first["weights"] and len(lines) == 2
    with pytest.raises(ConfigError, match="other settings"):
        tune_surface(TuneConfig(dataset=str(blockout_dataset.root), population=4, iterations=2, episodes=1,
                                workers=0), out)


def test_cli_tune_then_eval_uses_the_tuned_weights(blockout_dataset, tmp_path):
    from click.testing import CliRunner

    from packbench.cli import main
    from packbench.paths import data_root

    r = CliRunner().invoke(main, ["tune", "--dataset", str(blockout_dataset.root), "--population", "2",
                                  "--iterations", "1", "--episodes", "1", "--workers", "0"])
    assert r.exit_code == 0, r.output
    assert (data_root() / "tuned" / "surface-blockout.json").exists()
    r = CliRunner().invoke(main, ["eval", "--dataset", str(blockout_dataset.root), "--method", "surface-candidates",
                                  "-n", "1", "--workers", "0", "--sim-mode", "kinematic", "--out",
                                  str(tmp_path / "run"), "--no-progress"])
    assert r.exit_code == 0, r.output
    # the run says which weights it used: the tuned file shadows the shipped one
    assert "surface-candidates-v0: weights " in r.output and "tuned under the data root" in r.output
    assert "tuned in another environment" not in r.output
    r = CliRunner().invoke(main, ["eval", "--dataset", str(blockout_dataset.root), "--method", "surface-candidates",
                                  "-n", "1", "--workers", "0", "--sim-mode", "kinematic", "--set", "env.dg=1",
                                  "--out", str(tmp_path / "run-dg1"), "--no-progress"])
    assert r.exit_code == 0 and "tuned in another environment: env.dg 2 there, 1 here" in r.output, r.output
    setup = json.loads((tmp_path / "run" / "setup.json").read_text())
    assert setup["methods"]["surface-candidates-v0"] == SurfaceWeights.read(
        data_root() / "tuned" / "surface-blockout.json").identity()
