"""packbench experiment: each experiment's cells, the combined table, resuming and refused options."""

import json

import pandas as pd
import pytest
from click.testing import CliRunner

from packbench.bench.experiments import (
    ABLATION_METHODS,
    BUFFER_HEURISTICS,
    HEURISTICS,
    NOISE_SIGMAS,
    ExperimentConfig,
    experiment_cells,
    run_experiment,
)
from packbench.config import ConfigError
from packbench.registry import RegistryError


def _cells(name, **kw):
    return experiment_cells(ExperimentConfig(name=name, **kw))


def test_experiment_cells__online_is_one_cell_of_heuristics_surface_and_ours():
    (cell,) = _cells("online")
    assert cell.methods == (*HEURISTICS, "surface-candidates", "ours") and cell.buffer == 1


def test_experiment_cells__noise_sweeps_noise_sigma_in_aabb_diagonal_fractions():
    cells = _cells("noise", methods=("hm-candidates",))
    assert [c.env["noise_sigma"] for c in cells] == [0.0, 0.01, 0.03, 0.05, 0.10] == list(NOISE_SIGMAS)
    assert [c.key for c in cells] == ["sigma-0", "sigma-0.01", "sigma-0.03", "sigma-0.05", "sigma-0.1"]
    assert all(c.methods == ("hm-candidates",) for c in cells) and _cells("noise")[0].methods == ("ours",)


def test_experiment_cells__buffered_sizes_and_orders():
    cells = _cells("buffered")
    keys = {c.key: c for c in cells}
    assert [c.key for c in cells][:4] == ["K1", "K3", "K3-lfss", "K3-joint"] and len(cells) == 1 + 3 * 3
    assert keys["K1"].buffer == 1 and keys["K1"].order is None and set(BUFFER_HEURISTICS) <= set(keys["K1"].methods)
    assert keys["K10"].methods == ("ours", "pis-blbf", "lfss-ours") and keys["K10"].order is None
    lfss = keys["K5-lfss"]
    assert lfss.methods == BUFFER_HEURISTICS and (lfss.buffer, lfss.order) == (5, "lfss")
    only_heur = _cells("buffered", methods=("hm-candidates",))
    assert [c.key for c in only_heur] == ["K1", "K3-lfss", "K3-joint", "K5-lfss", "K5-joint", "K10-lfss", "K10-joint"]
    # pis-blbf reads its checkpoint (π_s) only with a buffer: the K1 cell does not get it
    pis = {c.key: c for c in _cells("buffered", methods=("pis-blbf", "hm-candidates"), checkpoint="ck")}
    assert pis["K1"].checkpoint is None and pis["K3"].checkpoint == "ck"
    assert {c.key: c for c in _cells("buffered", methods=("ours",), checkpoint="ck")}["K1"].checkpoint == "ck"


def test_experiment_cells__unseen_tests_the_checkpoint_on_unseen_and_all(tmp_path):
    cells = _cells("unseen", checkpoint="ck", shape_fraction=0.3, shape_seed=2)
    assert [c.key for c in cells] == ["unseen", "all"] and all(c.checkpoint == "ck" for c in cells)
    assert cells[0].env == {"shapes": {"subset": "unseen", "fraction": 0.3, "seed": 2}} and cells[1].env == {}


def test_experiment_cells__unseen_control_tests_the_all_shapes_weights_on_the_unseen_shapes():
    cells = _cells("unseen", checkpoint="ck", control="all", methods=("ours", "hm-candidates"), shape_seed=2)
    assert [c.key for c in cells] == ["unseen", "all", "unseen-control"]
    control = cells[-1]
    assert control.methods == ("ours",) and control.checkpoint == "all"  # heuristics: nothing to control
    assert control.env == cells[0].env == {"shapes": {"subset": "unseen", "fraction": 0.2, "seed": 2}}
    with pytest.raises(ConfigError, match="no learned method"):
        _cells("unseen", checkpoint="ck", control="all", methods=("hm-candidates",))
    with pytest.raises(ConfigError, match="control 'all': not used by the noise experiment"):
        ExperimentConfig("noise", control="all")


def test_experiment_identity__an_absent_control_leaves_earlier_folders_their_identity():
    from packbench.bench.experiments import _identity

    assert "control" not in _identity(ExperimentConfig("unseen", checkpoint="ck"))
    assert _identity(ExperimentConfig("unseen", checkpoint="ck", control="c"))["control"] == "c"


def test_run_experiment__unseen_refuses_a_control_trained_on_a_subset_or_another_dataset(blockout_dataset,
                                                                                        tmp_path):
    seen = _seen_checkpoint(blockout_dataset, tmp_path)
    cfg = ExperimentConfig("unseen", dataset=str(blockout_dataset.root), n=2, workers=0, checkpoint=seen,
                           control=seen)
    with pytest.raises(ConfigError, match="trained on the seen shapes .*the control is a policy trained on all"):
        run_experiment(cfg, tmp_path / "u", progress=False)
    from packbench.learned.policy import shipped_weights

    cfg = ExperimentConfig("unseen", dataset=str(blockout_dataset.root), n=2, workers=0, checkpoint=seen,
                           control=str(shipped_weights()["general"]))
    with pytest.raises(ConfigError, match="trained on dataset 'general', not 'blockout'"):
        run_experiment(cfg, tmp_path / "u", progress=False)
    assert not (tmp_path / "u").exists()


def test_experiment_cells__transfer_one_cell_per_shipped_weights():
    cells = _cells("transfer")
    assert cells[0].key == "heuristics" and "ours" not in cells[0].methods
    assert [(c.key, c.weights, c.methods) for c in cells[1:]] == [
        (f"weights-{w}", w, ("ours",)) for w in ("abc", "blockout", "general", "kitchen")]
    with pytest.raises(ConfigError, match="--weights cut16: no shipped weights"):
        _cells("transfer", weights=("cut16",))
    with pytest.raises(ConfigError, match="reference heuristics"):
        _cells("transfer", methods=("ours",))


def test_experiment_cells__ablation_takes_the_method_list():
    assert ExperimentConfig("ablation").methods is None
    assert ABLATION_METHODS == ("ours", "ours-complete", "ours-inline", "ours-orientation", "ours-heuristics")
    (cell,) = _cells("ablation", methods=("ours", "lfss-ours"))
    assert cell.methods == ("ours", "lfss-ours") and cell.env == {}
    cells = _cells("ablation")  # each variant in its own action space, the candidate set first
    assert [(c.key, c.methods, c.env) for c in cells] == [
        ("candidates", ("ours",), {}), ("complete", ("ours-complete",), {"action_space": "complete"}),
        ("inline", ("ours-inline",), {"action_space": "inline"}),
        ("orientation", ("ours-orientation",), {"action_space": "orientation"}),
        ("heuristics", ("ours-heuristics",), {"action_space": "heuristics"})]
    with pytest.raises(RegistryError, match="unknown method 'ours-nowhere'"):
        _cells("ablation", methods=("ours", "ours-nowhere"))


def test_experiment_config__refuses_options_the_experiment_does_not_use():
    with pytest.raises(ConfigError, match="weights .* not used by the noise experiment"):
        ExperimentConfig("noise", weights=("general",))
    with pytest.raises(ConfigError, match="checkpoint .* not used by the ablation experiment"):
        ExperimentConfig("ablation", checkpoint="x")
    with pytest.raises(ConfigError, match="shape_fraction .* not used by the online"):
        ExperimentConfig("online", shape_fraction=0.3)
    with pytest.raises(ConfigError, match="needs --checkpoint: the policy trained on the seen shapes"):
        ExperimentConfig("unseen")


def _noise(ds, **kw):
    return ExperimentConfig("noise", dataset=str(ds.root), methods=("hm-candidates",), sim_mode="kinematic",
                            **{"n": 2, "workers": 0, **kw})


def test_run_experiment__noise_writes_the_tables_and_resumes_without_replaying(blockout_dataset, tmp_path):
    out = tmp_path / "noise"
    result = run_experiment(_noise(blockout_dataset), out, progress=False, log=lambda m: None)
    table = pd.read_csv(result["paths"]["csv"])
    assert table["sigma"].tolist() == list(NOISE_SIGMAS) and (table["n_episodes"] == 2).all()
    assert table["reference"].iloc[0] == "(reference)" and table["reference"].iloc[1] == "hm-candidates-v0@sigma-0"
    assert table["diff_mean"].iloc[1:].abs().max() < 1e-12  # a heuristic reads no point cloud: noise changes nothing
    assert "| 10% |" in result["paths"]["md"].read_text() and r"\begin{tabular}" in result["paths"]["tex"].read_text()
    assert result["paths"]["plot"].name == "utility_vs_sigma.png" and result["paths"]["plot"].stat().st_size > 0
    for cell in ("sigma-0", "sigma-0.1"):
        assert json.loads((out / "cells" / cell / "setup.json").read_text())["setup"]["env_config"]["noise_sigma"] == \
            float(cell.split("-")[1])
    run_experiment(_noise(blockout_dataset), out, progress=False, log=lambda m: None)
    history = json.loads((out / "cells" / "sigma-0.03" / "run.json").read_text())["history"]
    assert [h["episodes_run"] for h in history] == [2, 0]
    with pytest.raises(ConfigError, match="use another --out"):
        run_experiment(_noise(blockout_dataset, seed=5), out, progress=False, log=lambda m: None)


def test_default_out__named_by_everything_but_workers(blockout_dataset):
    from packbench.bench.experiments import default_out

    assert default_out(_noise(blockout_dataset)) == default_out(_noise(blockout_dataset, workers=2))
    assert default_out(_noise(blockout_dataset)) != default_out(_noise(blockout_dataset, n=3))
    assert default_out(_noise(blockout_dataset)).parent.name == "experiments"


def test_run_experiment__unseen_refuses_a_checkpoint_not_trained_on_the_seen_shapes(blockout_dataset, tmp_path):
    from packbench.learned.policy import shipped_weights

    cfg = ExperimentConfig("unseen", dataset=str(blockout_dataset.root), n=2, workers=0,
                           checkpoint=str(shipped_weights()["blockout"]))
    with pytest.raises(ConfigError, match="records no training shapes"):
        run_experiment(cfg, tmp_path / "u", progress=False)
    assert not (tmp_path / "u").exists()


def test_experiment_cli__refuses_unused_options_and_missing_checkpoint():
    from packbench.cli import main

    r = CliRunner().invoke(main, ["experiment", "noise", "--weights", "general"])
    assert r.exit_code == 2 and "--weights: not used by the noise experiment" in r.output
    r = CliRunner().invoke(main, ["experiment", "transfer", "--shape-seed", "1"])
    assert r.exit_code == 2 and "--shape-seed: not used by the transfer experiment" in r.output
    r = CliRunner().invoke(main, ["experiment", "unseen"])
    assert r.exit_code == 2 and "needs --checkpoint" in r.output


def _seen_checkpoint(ds, tmp_path, seed=0):
    """The shipped BlockOut weights, recorded as trained on the seen shapes of split ``seed``."""
    import shutil

    from packbench.config import ShapeSplitConfig
    from packbench.datasets.sequences import shape_split_record
    from packbench.learned.policy import shipped_weights

    stem = shipped_weights()["blockout"]
    dst = tmp_path / "seen"
    shutil.copy(stem.with_suffix(".pt"), dst.with_suffix(".pt"))
    meta = json.loads(stem.with_suffix(".json").read_text())
    meta["extra"]["shapes"] = shape_split_record(ds, ShapeSplitConfig("seen", seed=seed))
    dst.with_suffix(".json").write_text(json.dumps(meta))
    return str(dst)


@pytest.mark.slow
def test_run_experiment__unseen_tests_on_unseen_and_all_against_the_best_heuristic(blockout_dataset, tmp_path):
    from packbench.bench.experiments import CONTROL_SHAPES
    from packbench.learned.policy import shipped_weights

    cfg = ExperimentConfig("unseen", dataset=str(blockout_dataset.root), n=2, workers=0, sim_mode="kinematic",
                           methods=("ours", "hm-candidates"), checkpoint=_seen_checkpoint(blockout_dataset, tmp_path),
                           control=str(shipped_weights()["blockout"]))
    result = run_experiment(cfg, tmp_path / "u", progress=False, log=lambda m: None)
    table = pd.read_csv(result["paths"]["csv"])
    assert table["shapes"].tolist() == ["unseen"] * 2 + ["all"] * 2 + [CONTROL_SHAPES]
    ours = table[table["method"] == "ours-v0"]
    assert ours["reference"].tolist() == ["hm-candidates-v0@unseen", "hm-candidates-v0@all", "ours-v0@unseen"]
    assert ours["diff_mean"].notna().all()
    control = ours.iloc[-1]  # the same weights in both cells here: a paired difference of zero
    assert control["diff_mean"] == 0 and control["utility_mean"] == ours.iloc[0]["utility_mean"]
    setup = json.loads((tmp_path / "u" / "cells" / "unseen" / "setup.json").read_text())["setup"]
    assert setup["shapes"]["subset"] == "unseen"
    other = ExperimentConfig("unseen", dataset=str(blockout_dataset.root), n=2, workers=0,
                             checkpoint=_seen_checkpoint(blockout_dataset, tmp_path), shape_seed=3)
    with pytest.raises(ConfigError, match="not on the seen shapes of this split"):
        run_experiment(other, tmp_path / "v", progress=False)


@pytest.mark.slow
def test_run_experiment__transfer_runs_ours_with_each_weights_against_the_heuristics(blockout_dataset, tmp_path):
    cfg = ExperimentConfig("transfer", dataset=str(blockout_dataset.root), n=2, workers=0, sim_mode="kinematic",
                           methods=("hm-candidates", "blbf-candidates"), weights=("blockout", "general"))
    result = run_experiment(cfg, tmp_path / "t", progress=False, log=lambda m: None)
    table = pd.read_csv(result["paths"]["csv"])
    ours = table[table["method"] == "ours-v0"].set_index("weights")
    assert set(ours.index) == {"blockout", "general"} and ours["diff_mean"].notna().all()
    best = table[table["weights"] == "-"].sort_values("utility_mean").iloc[-1]["method"]
    assert (ours["reference"] == f"{best}@heuristics").all()
    run = json.loads((tmp_path / "t" / "cells" / "weights-general" / "run.json").read_text())
    assert run["transfer"]["weights"] == "general" and "dtheta" in run["transfer"]["adapted_env"]


def _fake_cell(out, key, results):
    """A finished cell folder holding ``results`` (what ``evaluate`` leaves: episodes, run.json)."""
    from packbench.bench.metrics import episodes_to_frame

    folder = out / "cells" / key
    folder.mkdir(parents=True)
    (folder / "episodes.jsonl").write_text("".join(json.dumps(r.to_json()) + "\n" for r in results))
    episodes_to_frame(results).to_csv(folder / "episodes.csv", index=False)
    methods = list(dict.fromkeys(r.method for r in results))
    (folder / "run.json").write_text(json.dumps({"table_methods": methods, "sequences_sha256": "same"}))


def test_write_buffered_extras__pairs_against_ours_at_each_k_and_ordering_per_k(tmp_path):
    from packbench.bench.experiments import write_buffered_extras
    from packbench.types import EpisodeResult

    def ep(method, seq, u, picks=()):
        return EpisodeResult(method, seq, u, 3, u, (0.01,) * 3, "no_candidate", picks=picks)

    cells = [c for c in _cells("buffered", methods=("ours", "hm-candidates")) if c.setting["K"] in (1, 3)]
    first, last = ((0, 1, 3), (1, 1, 3)), ((2, 1, 3), (2, 1, 3))
    _fake_cell(tmp_path, "K1", [ep("ours-v0", s, 0.5) for s in (0, 1)] + [ep("hm-candidates-v0", s, 0.4)
                                                                          for s in (0, 1)])
    _fake_cell(tmp_path, "K3", [ep("ours-v0", 0, 0.60, first), ep("ours-v0", 1, 0.70, first)])
    _fake_cell(tmp_path, "K3-lfss", [ep("hm-candidates-v0", 0, 0.55, first), ep("hm-candidates-v0", 1, 0.61, first)])
    _fake_cell(tmp_path, "K3-joint", [ep("hm-candidates-v0", 0, 0.50, last), ep("hm-candidates-v0", 1, 0.64, last)])
    paths = write_buffered_extras(cells, tmp_path)
    pairs = pd.read_csv(paths["pairs_csv"]).set_index("method")
    assert set(pairs.index) == {"hm-candidates-v0 (lfss)", "hm-candidates-v0 (joint)"} and (pairs["K"] == 3).all()
    assert pairs.loc["hm-candidates-v0 (lfss)", "diff_mean"] == pytest.approx(-0.07)  # (-0.05 - 0.09) / 2
    assert pairs.loc["hm-candidates-v0 (joint)", "diff_mean"] == pytest.approx(-0.08)
    assert "| 3 | hm-candidates-v0 (lfss) | -7.00 ±" in paths["pairs_md"].read_text()
    ordering = pd.read_csv(paths["ordering_csv"]).set_index("method")
    assert ordering.loc["hm-candidates-v0 (joint)", "rank_norm_mean"] == 1.0  # always the smallest
    assert ordering.loc["ours-v0", "rank_norm_mean"] == pytest.approx(0.25) and (ordering["K"] == 3).all()
    assert paths["pick_rank"].name == "pick_rank.png" and paths["pick_rank"].stat().st_size > 1000


def test_experiment_cells__transfer_adds_a_cell_for_a_checkpoint_of_ones_own(blockout_dataset, tmp_path):
    import math
    import shutil

    from packbench.config import ShapeSplitConfig
    from packbench.datasets.sequences import shape_split_record
    from packbench.learned.policy import shipped_weights

    stem = shipped_weights()["general"]  # General's weights, recorded as trained on some of its shapes
    dst = tmp_path / "subset"
    shutil.copy(stem.with_suffix(".pt"), dst.with_suffix(".pt"))
    meta = json.loads(stem.with_suffix(".json").read_text())
    meta["extra"].update(dataset="general", dataset_objects=[f"o{i}" for i in range(10)],
                         shapes={**shape_split_record(blockout_dataset, ShapeSplitConfig("seen")), "n_shapes": 6})
    dst.with_suffix(".json").write_text(json.dumps(meta))
    cells = _cells("transfer", dataset=str(blockout_dataset.root), weights=("blockout",), checkpoint=str(dst))
    assert [c.key for c in cells] == ["heuristics", "weights-blockout", "checkpoint"]
    cell = cells[-1]
    assert cell.methods == ("ours",) and cell.checkpoint == str(dst) and cell.weights is None
    assert cell.setting == {"weights": "checkpoint: general, 6 of 10 shapes"}
    assert math.isclose(cell.env["dtheta"], math.pi / 4)  # General's rotation step, not BlockOut's π/2
