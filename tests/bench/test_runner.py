import json

import numpy as np
import pandas as pd
import pytest

from packbench.bench.runner import EvalConfig, check_setup, episode_seed, evaluate, load_episode_records


@pytest.fixture()
def ds_path(blockout_dataset):
    return str(blockout_dataset.root)


def _cfg(ds_path, **kw):
    base = dict(dataset=ds_path, methods=("blbf-candidates", "random-candidate"), n=3, seed=11, workers=0,
                env={"sim": {"mode": "kinematic"}})
    base.update(kw)
    return EvalConfig(**base)


def test_evaluate__same_seed_same_table(ds_path, tmp_path):
    df1, s1 = evaluate(_cfg(ds_path), tmp_path / "a", progress=False)
    df2, s2 = evaluate(_cfg(ds_path), tmp_path / "b", progress=False)
    cols = ["method", "sequence_id", "utility", "n_packed", "product_utility", "termination"]
    pd.testing.assert_frame_equal(df1[cols], df2[cols])
    assert (tmp_path / "a" / "sequences.jsonl").read_text() == (tmp_path / "b" / "sequences.jsonl").read_text()
    run = json.loads((tmp_path / "a" / "run.json").read_text())
    assert run["sequences_sha256"] and run["n_sequences"] == 3 and run["methods"] == ["blbf-candidates-v0",
                                                                                        "random-candidate-v0"]
    for name in ("summary.csv", "summary.md", "summary.tex", "episodes.csv"):
        assert (tmp_path / "a" / name).stat().st_size > 0


def test_evaluate__workers_match_in_process(ds_path, tmp_path):
    df0, _ = evaluate(_cfg(ds_path, methods=("blbf-candidates",), n=2), tmp_path / "a", progress=False)
    df2, _ = evaluate(_cfg(ds_path, methods=("blbf-candidates",), n=2, workers=2), tmp_path / "b", progress=False)
    assert df0["utility"].tolist() == df2["utility"].tolist()


def test_evaluate__resumes_after_interruption(ds_path, tmp_path):
    out = tmp_path / "run"
    full, _ = evaluate(_cfg(ds_path), out, progress=False)
    recs = load_episode_records(out / "episodes.jsonl")
    # simulate a kill: keep two finished episodes and a torn half line
    lines = (out / "episodes.jsonl").read_text().splitlines()
    (out / "episodes.jsonl").write_text("\n".join(lines[:2]) + "\n" + lines[2][: len(lines[2]) // 2])
    resumed, _ = evaluate(_cfg(ds_path), out, progress=False)
    assert len(resumed) == len(recs) == 6
    assert resumed["utility"].tolist() == full["utility"].tolist()


def test_evaluate__summary_values_match_episodes(ds_path, tmp_path):
    df, summary = evaluate(_cfg(ds_path), tmp_path / "r", progress=False)
    for m, g in df.groupby("method"):
        row = summary.set_index("method").loc[m]
        u = g["utility"].to_numpy()
        assert row["utility_mean"] == pytest.approx(u.mean())
        assert row["utility_var_1e3"] == pytest.approx(((u - u.mean()) ** 2).mean() * 1e3)
        assert row["n_packed_mean"] == pytest.approx(g["n_packed"].mean())
    best = summary["utility_mean"].max()
    assert summary.set_index("method")["gap"].to_dict() == pytest.approx(
        {m: (best - u) / best for m, u in summary.set_index("method")["utility_mean"].items()})


def test_evaluate__buffered_with_lfss(ds_path, tmp_path):
    df, _ = evaluate(_cfg(ds_path, methods=("blbf-candidates",), buffer=3, order="lfss", n=2), tmp_path / "k",
                     progress=False)
    assert (df["n_packed"] > 0).all()


def test_evaluate__refuses_other_test_set_in_same_folder(ds_path, tmp_path):
    evaluate(_cfg(ds_path, n=2), tmp_path / "r", progress=False)
    with pytest.raises(ValueError, match="use another --out"):
        evaluate(_cfg(ds_path, n=3), tmp_path / "r", progress=False)


def test_evaluate__adds_methods_to_a_folder_but_refuses_another_setup(ds_path, tmp_path):
    out = tmp_path / "r"
    evaluate(_cfg(ds_path, methods=("blbf-candidates",), n=2), out, progress=False)
    first = load_episode_records(out / "episodes.jsonl")
    df, summary = evaluate(_cfg(ds_path, n=2), out, progress=False)  # + random-candidate
    assert load_episode_records(out / "episodes.jsonl")[:2] == first  # old episodes kept, not rerun
    assert sorted(summary["method"]) == ["blbf-candidates-v0", "random-candidate-v0"] and len(df) == 4
    # A run of only the new method still tables the whole folder.
    df, summary = evaluate(_cfg(ds_path, methods=("random-candidate",), n=2), out, progress=False)
    assert sorted(summary["method"]) == ["blbf-candidates-v0", "random-candidate-v0"]
    assert len(df) == 4 and set(pd.read_csv(out / "episodes.csv")["method"]) == set(summary["method"])
    run = json.loads((out / "run.json").read_text())
    assert run["methods"] == ["random-candidate-v0"] and len(run["table_methods"]) == 2
    assert [h["episodes_run"] for h in run["history"]] == [2, 2, 0]
    with pytest.raises(ValueError, match=r"env.sim.mode: folder has .kinematic., this run .partial.*use another --out"):
        evaluate(_cfg(ds_path, n=2, env={"sim": {"mode": "partial"}}), out, progress=False)
    with pytest.raises(ValueError, match=r"buffer: folder has 1, this run 3"):
        evaluate(_cfg(ds_path, n=2, buffer=3), out, progress=False)


def test_evaluate__refuses_a_test_set_made_from_another_build_of_the_dataset(ds_path, blockout_dataset, tmp_path):
    from packbench.datasets.sequences import generate_sequences, read_sequences, write_sequences
    from packbench.datasets.store import load_dataset
    from packbench.env.factory import make_generator

    assert blockout_dataset.content_hash == load_dataset(blockout_dataset.root).content_hash  # stable on reload
    seqs = generate_sequences(make_generator(blockout_dataset)[0], 2, 3, "test")
    good, other = tmp_path / "good.jsonl", tmp_path / "other.jsonl"
    write_sequences(good, seqs, {"dataset": "blockout", "dataset_content_hash": blockout_dataset.content_hash})
    write_sequences(other, seqs, {"dataset": "blockout", "dataset_content_hash": "0123456789abcdef"})
    _, summary = evaluate(_cfg(ds_path, methods=("blbf-candidates",), sequences=str(good)), tmp_path / "a",
                          progress=False)
    assert summary["n_episodes"].tolist() == [2]
    with pytest.raises(ValueError, match=r"other\.jsonl: made from a blockout build of content hash 0123456789abcdef"):
        evaluate(_cfg(ds_path, methods=("blbf-candidates",), sequences=str(other)), tmp_path / "b", progress=False)
    assert read_sequences(good)[2]["dataset_content_hash"] == blockout_dataset.content_hash


def test_check_setup__ignores_keys_an_older_folder_never_recorded(tmp_path):
    check_setup(tmp_path, {"seed": 0}, {})
    check_setup(tmp_path, {"seed": 0, "dataset_content_hash": "abcd"}, {})  # resumes an older folder
    with pytest.raises(ValueError, match="dataset_content_hash: folder has 'abcd', this run 'ef01'"):
        check_setup(tmp_path, {"seed": 0, "dataset_content_hash": "ef01"}, {})


def test_check_setup__refuses_other_weights_for_a_learned_method(tmp_path):
    setup = {"seed": 0, "buffer": 1}
    check_setup(tmp_path, setup, {"hm-v0": "", "ours-v0": "aaaa"})
    check_setup(tmp_path, setup, {"ours-v0": "aaaa", "blbf-v0": ""})  # same weights, one more method
    assert json.loads((tmp_path / "setup.json").read_text())["methods"] == {"hm-v0": "", "ours-v0": "aaaa",
                                                                             "blbf-v0": ""}
    with pytest.raises(ValueError, match="ours-v0: its weights differ"):
        check_setup(tmp_path, setup, {"ours-v0": "bbbb"})


def test_method_identity__is_empty_for_heuristics():
    from packbench.bench.runner import _method_identity, make_method

    assert _method_identity(make_method("hm", None, None)) == ""


def test_make_method__passes_the_dataset_and_only_the_settings_a_method_names(blockout_dataset):
    pytest.importorskip("torch")
    from packbench.baselines.ordering import LFSS
    from packbench.bench.runner import make_method
    from packbench.env.factory import env_config_for
    from packbench.learned.policy import WEIGHTS_DIR

    env_cfg = env_config_for(blockout_dataset, {"buffer_size": 3})
    assert isinstance(make_method("hm", blockout_dataset, env_cfg, "lfss", "ignored.pt").order, LFSS)
    online = env_config_for(blockout_dataset)
    ours = make_method("ours", blockout_dataset, online)
    # the weights of the dataset it is evaluated on, checked against the run's environment
    assert ours.source == WEIGHTS_DIR / "blockout" and ours.env_config is online


@pytest.mark.parametrize("method_id", ["ours", "lfss-ours", "pis-blbf"])
@pytest.mark.parametrize("order", ["lfss", "joint"])
def test_make_method__order_is_refused_by_a_method_that_picks_the_object_itself(blockout_dataset, method_id, order):
    from packbench.bench.runner import make_method
    from packbench.env.factory import env_config_for

    with pytest.raises(ValueError, match=rf"method '{method_id}-v0' does not take --order {order}: it picks the "
                                         rf"buffered object itself .*evaluate {method_id} without it"):
        make_method(method_id, blockout_dataset, env_config_for(blockout_dataset, {"buffer_size": 3}), order)


def test_evaluate__ours_with_order_is_refused_before_any_work(ds_path, tmp_path):
    with pytest.raises(ValueError, match="'ours-v0' does not take --order lfss"):
        evaluate(_cfg(ds_path, methods=("blbf", "ours"), buffer=3, order="lfss", n=1), tmp_path / "r", progress=False)
    assert not (tmp_path / "r").exists()


def test_make_method__ours_on_a_dataset_without_weights_is_refused(blockout_dataset):
    pytest.importorskip("torch")
    from dataclasses import replace

    from packbench.bench.runner import make_method
    from packbench.env.factory import env_config_for
    from packbench.learned.checkpoint import CheckpointError

    renamed = replace(blockout_dataset, manifest={**blockout_dataset.manifest, "name": "unshipped"})
    with pytest.raises(CheckpointError, match="no shipped weights for dataset 'unshipped'"):
        make_method("ours", renamed, env_config_for(blockout_dataset))


def test_evaluate__refuses_a_checkpoint_no_method_takes(ds_path, tmp_path):
    from packbench.config import ConfigError

    with pytest.raises(ConfigError, match="none of the methods blbf-candidates-v0 reads a checkpoint at K = 1"):
        evaluate(_cfg(ds_path, methods=("blbf-candidates",), checkpoint="policy.pt"), tmp_path / "r", progress=False)
    assert not (tmp_path / "r").exists()


def test_evaluate__refuses_a_checkpoint_for_pis_blbf_without_a_buffer(ds_path, tmp_path):
    # at K = 1 pis-blbf is its heuristic: the checkpoint would be recorded and never read
    from packbench.config import ConfigError

    with pytest.raises(ConfigError, match="pis-blbf only with a buffer"):
        evaluate(_cfg(ds_path, methods=("pis-blbf",), checkpoint="policy.pt"), tmp_path / "r", progress=False)
    assert not (tmp_path / "r").exists()


def test_episode_seed__differs_by_sequence_not_method():
    assert episode_seed(0, 1) != episode_seed(0, 2)
    assert episode_seed(0, 1) == episode_seed(0, 1)


def test_evaluate__ray_backend_matches_local(ds_path, tmp_path):
    pytest.importorskip("ray")
    local, _ = evaluate(_cfg(ds_path, n=2), tmp_path / "l", progress=False)
    ray_df, _ = evaluate(_cfg(ds_path, n=2, backend="ray"), tmp_path / "r", progress=False)
    cols = ["method", "sequence_id", "utility", "n_packed"]
    pd.testing.assert_frame_equal(local[cols], ray_df[cols])


@pytest.fixture()
def home_ds_path(blockout_dataset, _packbench_home):
    """The BlockOut dataset copied into this test's data root."""
    import shutil

    dst = _packbench_home / "datasets" / blockout_dataset.root.name
    shutil.copytree(blockout_dataset.root, dst)
    return str(dst)


def _strings(node):
    if isinstance(node, dict):
        for v in node.values():
            yield from _strings(v)
    elif isinstance(node, list):
        for v in node:
            yield from _strings(v)
    elif isinstance(node, str):
        yield node


def test_evaluate__run_folder_records_paths_relative_to_the_data_root(home_ds_path, tmp_path, _packbench_home,
                                                                      monkeypatch):
    import shutil

    from packbench.bench.runner import load_run_dataset

    evaluate(_cfg(home_ds_path, methods=("blbf-candidates",), n=1), tmp_path / "a", progress=False)
    seq = tmp_path / "a" / "sequences.jsonl"  # a test set outside the data root
    out = tmp_path / "b"
    evaluate(_cfg(home_ds_path, methods=("blbf-candidates",), n=1, sequences=str(seq)), out, progress=False)
    run = json.loads((out / "run.json").read_text())
    assert run["dataset_path"] == "datasets/blockout-v2"
    assert (run["config"]["dataset"], run["config"]["sequences"]) == ("datasets/blockout-v2", "sequences.jsonl")
    for name in ("run.json", "setup.json"):
        machine = [v for v in _strings(json.loads((out / name).read_text())) if v.startswith("/") or "/tmp" in v]
        assert machine == [], name
    moved = tmp_path / "moved_home"  # the data root moves (another machine): the run still finds its dataset
    shutil.move(_packbench_home, moved)
    monkeypatch.setenv("PACKBENCH_HOME", str(moved))
    assert load_run_dataset(out).root == moved / "datasets" / "blockout-v2"


def test_recorded_config__names_shipped_weights_by_their_package_path(tmp_path):
    from packbench.bench.runner import EvalConfig, _recorded_config
    from packbench.learned.policy import shipped_weights

    stem = shipped_weights()["blockout"]
    rec = _recorded_config(EvalConfig(dataset="blockout", methods=("ours",), checkpoint=str(stem)))
    assert rec["checkpoint"] == "packbench/learned/weights/blockout"
    rec = _recorded_config(EvalConfig(dataset="blockout", methods=("ours",), checkpoint=str(tmp_path / "x" / "best")))
    assert rec["checkpoint"] == "best"  # outside the data root and the package: its file name only


def test_load_run_dataset__finds_an_outside_dataset_by_name_and_checks_its_content(ds_path, tmp_path,
                                                                                    _packbench_home):
    import shutil

    from packbench.bench.runner import load_run_dataset
    from packbench.datasets.store import DatasetError

    out = tmp_path / "r"
    evaluate(_cfg(ds_path, methods=("blbf-candidates",), n=1), out, progress=False)
    run = json.loads((out / "run.json").read_text())
    assert run["dataset_path"] is None and run["config"]["dataset"] == "blockout-v2"  # outside: its name only
    with pytest.raises(DatasetError):  # not under this data root
        load_run_dataset(out)
    shutil.copytree(ds_path, _packbench_home / "datasets" / "blockout-v2")
    assert load_run_dataset(out).content_hash == run["dataset_content_hash"]
    run["dataset_content_hash"] = "0" * 16
    (out / "run.json").write_text(json.dumps(run))
    with pytest.raises(ValueError, match="played on dataset 'blockout' with content 0000000000000000"):
        load_run_dataset(out)


def test_render_and_report__write_readable_pngs(home_ds_path, tmp_path):
    from PIL import Image

    from packbench.bench.render import render_episode
    from packbench.bench.report import write_report

    out = tmp_path / "r"
    df, _ = evaluate(_cfg(home_ds_path, n=1), out, progress=False)
    png, gif = render_episode(out, 0, "blbf-candidates", (160, 120))
    img = np.asarray(Image.open(png))
    assert img.shape[:2] == (120, 160) and img.std() > 5
    n_packed = int(df[df.method == "blbf-candidates-v0"]["n_packed"].iloc[0])
    assert 2 <= Image.open(gif).n_frames <= n_packed + 1  # Pillow merges identical consecutive frames
    _, paths = write_report(df, out)
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) >= 4


def test_env_config_diffs__new_fields_at_their_default_pass_removed_or_changed_ones_do_not():
    from packbench.bench.runner import env_config_diffs
    from packbench.config import EnvConfig, to_dict

    now = to_dict(EnvConfig())
    older = json.loads(json.dumps(now))
    del older["fallout"]  # a folder written before the fall-out rule existed
    assert env_config_diffs(older, now) == []
    assert env_config_diffs(older, {**now, "fallout": "discard"})[0].startswith("env.fallout: 'discard'")
    older["sim"]["bounds_tol_m"] = 0.01  # a setting that has since moved
    assert "no such setting" in env_config_diffs(older, now)[0]
    assert env_config_diffs(now, {**now, "dg": 1}) == ["env.dg: folder has 2, this run 1"]


def test_episode_result__json_round_trip_and_old_records():
    from packbench.types import EpisodeResult, Placement

    r = EpisodeResult("hm-v0", 3, 0.5, 2, 0.6, (0.01, 0.02), "no_candidate",
                      (Placement("a", 0, 0.0, 0.0, 0.0, 0.0), Placement("b", 1, 1.57, 0.1, 0.0, 0.06)),
                      "full", 7, "discard", 1)
    assert EpisodeResult.from_json(json.loads(json.dumps(r.to_json()))) == r
    old = {k: v for k, v in r.to_json().items() if k not in ("fallout", "n_discarded", "sim_mode")}
    back = EpisodeResult.from_json(old)
    assert (back.fallout, back.n_discarded, back.sim_mode) == ("end", 0, "full")


def test_env_config_diffs__a_folder_from_before_a_field_ran_with_its_old_value():
    from packbench.bench.runner import env_config_diffs
    from packbench.config import ENV_BEFORE_FIELD, EnvConfig, to_dict

    def at(d, key):  # the dict holding a dotted key's last part, and that part
        *parents, last = key.split(".")
        for p in parents:
            d = d[p]
        return d, last

    now = to_dict(EnvConfig())
    older = json.loads(json.dumps(now))
    legacy = json.loads(json.dumps(now))
    for key, old_value in ENV_BEFORE_FIELD.items():  # written before these fields existed
        d, last = at(older, key)
        del d[last]
        d, last = at(legacy, key)
        d[last] = old_value
    assert env_config_diffs(older, legacy) == []
    changed = [k for k, v in ENV_BEFORE_FIELD.items() if at(now, k)[0][at(now, k)[1]] != v]
    assert "object_maps" in changed
    diffs = env_config_diffs(older, now)
    assert len(diffs) == len(changed) and all("ran before it existed" in d for d in diffs)
    assert any("--set env.object_maps=mesh continues them" in d for d in diffs)


# --------------------------------------------------------------------------- shapes and transfer
def test_evaluate__unseen_shapes_recorded_in_setup_and_sequences(ds_path, tmp_path):
    from packbench.datasets.sequences import read_sequences

    out = tmp_path / "u"
    evaluate(_cfg(ds_path, methods=("blbf-candidates",), n=2, env={"sim": {"mode": "kinematic"},
                                                                    "shapes": {"subset": "unseen"}}), out,
             progress=False)
    setup = json.loads((out / "setup.json").read_text())["setup"]
    held = setup["shapes"]["held_out"]
    assert setup["shapes"]["subset"] == "unseen" and setup["env_config"]["shapes"]["subset"] == "unseen"
    seqs, _, header = read_sequences(out / "sequences.jsonl")
    assert header["shapes"]["held_out"] == held and {it.object for s in seqs for it in s.items} <= set(held)
    assert json.loads((out / "run.json").read_text())["shapes"]["subset"] == "unseen"
    with pytest.raises(ValueError, match="env.shapes.subset"):  # the same folder on all shapes: another setup
        evaluate(_cfg(ds_path, methods=("blbf-candidates",), n=2), out, progress=False)


def test_evaluate__weights_records_the_transfer_and_adapts_dtheta(ds_path, tmp_path):
    lines = []
    out = tmp_path / "t"
    evaluate(_cfg(ds_path, methods=("ours",), n=1, weights="general"), out, progress=False, log=lines.append)
    run = json.loads((out / "run.json").read_text())
    adapted = run["transfer"]["adapted_env"]["dtheta"]
    assert run["transfer"]["weights"] == "general" and run["config"]["weights"] == "general"
    assert adapted == {"dataset": pytest.approx(np.pi / 2), "weights": pytest.approx(np.pi / 4)}
    assert run["env_config"]["dtheta"] == pytest.approx(np.pi / 4)
    assert json.loads((out / "setup.json").read_text())["setup"]["transfer"]["weights"] == "general"
    assert any("transfer: env.dtheta" in m for m in lines)


def test_evaluate__weights_keep_a_dtheta_the_user_set_and_refuse_it(ds_path, tmp_path):
    from packbench.learned.checkpoint import CheckpointMismatchError

    with pytest.raises(CheckpointMismatchError, match="dtheta"):
        evaluate(_cfg(ds_path, methods=("ours",), n=1, weights="general",
                      env={"sim": {"mode": "kinematic"}, "dtheta": float(np.pi / 2)}), tmp_path / "t", progress=False)


def test_eval_config__weights_refusals(ds_path, tmp_path):
    from packbench.config import ConfigError
    from packbench.learned.checkpoint import CheckpointError

    with pytest.raises(ConfigError, match="give one"):
        _cfg(ds_path, methods=("ours",), checkpoint="x", weights="general")
    with pytest.raises(ConfigError, match="none of the methods"):
        evaluate(_cfg(ds_path, methods=("blbf-candidates",), weights="general"), tmp_path / "a", progress=False)
    with pytest.raises(CheckpointError, match=r"--weights cut16: .*have: abc, blockout, general, kitchen"):
        evaluate(_cfg(ds_path, methods=("ours",), weights="cut16"), tmp_path / "b", progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_run_hash__unchanged_for_runs_without_weights(ds_path):
    from packbench.bench.runner import _HASH_EXCLUDE, run_hash
    from packbench.config import config_hash, to_dict

    cfg = _cfg(ds_path)
    old = {k: v for k, v in to_dict(cfg).items() if k not in (*_HASH_EXCLUDE, "weights")}
    assert run_hash(cfg) == config_hash(old) != run_hash(_cfg(ds_path, methods=("ours",), weights="general"))


def test_evaluate__a_known_optimum_dataset_is_played_on_its_instances_with_optimality_gaps(cut_dataset, tmp_path):
    from packbench.bench.report import format_table
    from packbench.build.certificate import load_certificates

    ds, _, _ = cut_dataset
    inst, sha, certs = load_certificates(ds)
    cfg = EvalConfig(dataset=str(ds.root), methods=("blbf",), workers=0)  # n: every instance
    df, summary = evaluate(cfg, tmp_path / "run", progress=False)
    assert json.loads((tmp_path / "run" / "run.json").read_text())["sequences_sha256"] == sha
    assert sorted(df["sequence_id"]) == [s.sequence_id for s in inst]
    for r in load_episode_records(tmp_path / "run" / "episodes.jsonl"):
        u_star = certs[r["sequence_id"]]["u_star"]
        assert r["u_star"] == u_star and r["opt_gap"] == pytest.approx((u_star - r["utility"]) / u_star)
    assert summary["opt_gap_mean"].iloc[0] == pytest.approx(df["opt_gap"].mean())
    assert 0.0 <= summary["opt_gap_mean"].iloc[0] <= 1.0
    assert "opt-gap%" in format_table(summary) and "opt_gap" in (tmp_path / "run" / "episodes.csv").read_text()


def test_evaluate__refuses_more_sequences_than_a_known_optimum_dataset_holds(cut_dataset, tmp_path):
    ds, _, _ = cut_dataset
    with pytest.raises(ValueError, match=r"-n 3: .* holds 2 known-optimum instances; ask for 2 or fewer"):
        evaluate(EvalConfig(dataset=str(ds.root), methods=("blbf",), n=3, workers=0), tmp_path / "run",
                 progress=False)
    assert not (tmp_path / "run").exists()


def test_evaluate__generated_sequences_on_a_known_optimum_dataset_get_no_gap(cut_dataset, tmp_path):
    ds, _, _ = cut_dataset
    cfg = EvalConfig(dataset=str(ds.root), methods=("blbf",), n=1, generator="uniform", workers=0,
                     env={"sim": {"mode": "kinematic"}})
    df, summary = evaluate(cfg, tmp_path / "run", progress=False)
    assert "opt_gap" not in df.columns and "opt_gap_mean" not in summary.columns


def test_evaluate__refuses_a_cut_dataset_without_its_certificates(cut_dataset, tmp_path):
    import shutil

    from packbench.build.certificate import CERTIFICATES_FILE

    ds, _, _ = cut_dataset
    root = tmp_path / "copy"
    shutil.copytree(ds.root, root)
    (root / CERTIFICATES_FILE).unlink()
    with pytest.raises(ValueError, match="a cut dataset without certificates.json"):
        evaluate(EvalConfig(dataset=str(root), methods=("blbf",), workers=0), tmp_path / "run", progress=False)


def test_evaluate__a_sequences_file_of_another_split_is_said_and_recorded(blockout_dataset, ds_path, tmp_path):
    import json

    from packbench.datasets.sequences import generate_sequences, sequence_header, write_sequences
    from packbench.env.factory import make_generator

    gen, gen_id = make_generator(blockout_dataset)
    path = tmp_path / "val.jsonl"
    write_sequences(path, generate_sequences(gen, 2, 1, "validation"),
                    sequence_header(blockout_dataset, gen_id, 1, "validation"))
    lines = []
    evaluate(_cfg(ds_path, methods=("blbf-candidates",), n=None, sequences=str(path)), tmp_path / "r",
             progress=False, log=lines.append)
    assert any("sequences of the validation split, not the test split" in ln for ln in lines), lines
    assert json.loads((tmp_path / "r" / "run.json").read_text())["sequences_split"] == "validation"
    evaluate(_cfg(ds_path, methods=("blbf-candidates",), n=2), tmp_path / "t", progress=False, log=lines.append)
    assert json.loads((tmp_path / "t" / "run.json").read_text())["sequences_split"] == "test"


def test_load_episode_records__skips_only_a_torn_last_line(tmp_path):
    from packbench.bench.runner import load_episode_records

    path = tmp_path / "episodes.jsonl"
    path.write_text('{"method": "a", "sequence_id": 0}\n{"method": "a", "seq')
    assert load_episode_records(path) == [{"method": "a", "sequence_id": 0}]
    path.write_text('{"method": "a", "sequence_id": 0}\n{"meth\n{"method": "a", "sequence_id": 2}\n')
    with pytest.raises(ValueError, match=r"episodes\.jsonl:2: not an episode record .*the file is damaged"):
        load_episode_records(path)
