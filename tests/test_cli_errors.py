"""Every bad input to the CLI gets one line naming the value or file, and exit status 2."""

import errno

import pytest
from click.testing import CliRunner

from packbench.cli import main


def _run(args):
    return CliRunner().invoke(main, args)


def _one_error(r, *needles):
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output
    assert any(needle in r.output for needle in needles), r.output


@pytest.mark.parametrize("args, needle", [
    (["--buffer", "0"], "--buffer"),
    (["--buffer", "-2"], "--buffer"),
    (["-n", "0"], "'-n'"),
    (["--workers", "-1"], "--workers"),
    (["--episode-timeout", "0"], "--episode-timeout"),
    (["--retries", "-1"], "--retries"),
    (["--set", "env.dg=0"], "EnvConfig.dg"),
    (["--set", "env.n_candidates=0"], "EnvConfig.n_candidates"),
    (["--set", "env.dtheta=-1"], "EnvConfig.dtheta"),
    (["--set", "env.sim.time_step_s=0"], "SimConfig.time_step_s"),
    (["--set", "env.sim.mode=fast"], "SimConfig.mode"),
    (["--set", "env.sim=3"], "--set env.sim=3"),
    (["--set", "dg=1"], "spelt env.KEY=VALUE"),
    (["--sim-mode", "full", "--set", "env.sim.mode=kinematic"], "contradicts --set env.sim.mode"),
    (["--buffer", "2", "--set", "env.buffer_size=3"], "contradicts --set env.buffer_size"),
    (["--set", "env.buffer_size=0"], "EvalConfig.buffer: expected an integer >= 1, got 0"),
    (["--set", "env.shapes.fraction=0.3"], "env.shapes.fraction=0.3: it sets the held-out split"),
    (["--shapes", "all", "--set", "env.shapes.seed=2"], "env.shapes.seed=2: it sets the held-out split"),
])
def test_cli_eval__out_of_range_and_contradicting_options_are_refused(blockout_dataset, tmp_path, args, needle):
    out = tmp_path / "run"
    r = _run(["eval", "--dataset", str(blockout_dataset.root), "--method", "blbf-candidates", "-n", "1",
              "--workers", "0", "--out", str(out), *args])
    _one_error(r, needle)
    assert not out.exists()  # nothing is left behind


@pytest.mark.parametrize("args, needle", [
    (["--limit", "-1"], "--limit"), (["--limit", "0"], "--limit"), (["--workers", "-1"], "--workers"),
    (["--timeout", "0"], "--timeout"),
])
def test_cli_prepare__out_of_range_options_are_refused(args, needle):
    _one_error(_run(["prepare", "blockout", *args]), needle)


def test_cli__train_and_sequences_ranges_are_checked(blockout_dataset, tmp_path):
    _one_error(_run(["sequences", str(blockout_dataset.root), "--n", "0", "--out", str(tmp_path / "s.jsonl")]),
               "--n")
    _one_error(_run(["train", "--dataset", str(blockout_dataset.root), "--steps", "0"]), "--steps")
    _one_error(_run(["train", "--dataset", str(blockout_dataset.root), "--set", "sim_mode=full"]),
               "the training physics is spelt env.sim.mode, as in eval and tune")
    _one_error(_run(["train", "--dataset", str(blockout_dataset.root), "--sim-mode", "partial", "--set",
                     "env.sim.mode=full"]), "--sim-mode partial contradicts --set env.sim.mode=full")
    _one_error(_run(["train", "--dataset", str(blockout_dataset.root), "--steps", "1", "--set", "net.dh=0.02"]),
               "TrainConfig.net.dh: the network takes it from env.dh")
    _one_error(_run(["train", "--dataset", str(blockout_dataset.root), "--steps", "1", "--set", "env.sim=full"]),
               "TrainConfig.env.sim: expected a group of settings")
    _one_error(_run(["train", "--dataset", str(blockout_dataset.root), "--steps", "1", "--set", "env=3", "--set",
                     "env.dg=1"]), "--set env.dg: env was given a value (3)")
    _one_error(_run(["train", "--dataset", str(blockout_dataset.root), "--steps", "1", "--sim-mode", "full", "--set",
                     "env=5"]), "--set env=5: expected a group of settings")
    _one_error(_run(["train", "--dataset", str(blockout_dataset.root), "--steps", "10", "--set", "steps=20"]),
               "--steps 10 contradicts --set steps=20")
    _one_error(_run(["train", "--dataset", str(blockout_dataset.root), "--set", "rainbow.lr=1e-3"]),
               "not a second door")


def test_cli__out_below_a_regular_file_is_one_line(blockout_dataset, tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    _one_error(_run(["eval", "--dataset", str(blockout_dataset.root), "--method", "blbf-candidates", "-n", "1",
                     "--workers", "0", "--out", str(f / "run")]), str(f))
    _one_error(_run(["sequences", str(blockout_dataset.root), "--n", "1", "--out", str(f / "s.jsonl")]), str(f))
    _one_error(_run(["prepare", "blockout", "--workers", "0", "--no-progress", "--out", str(f / "ds")]), str(f))


def test_cli__a_full_disk_is_one_line(blockout_dataset, tmp_path, monkeypatch):
    import packbench.datasets.sequences as sequences

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "s.jsonl"))

    monkeypatch.setattr(sequences, "atomic_write_text", full)
    r = _run(["sequences", str(blockout_dataset.root), "--n", "1", "--out", str(tmp_path / "s.jsonl")])
    _one_error(r, "No space left on device")
    assert "free some space" in r.output


def test_cli_eval__an_empty_sequences_file_leaves_nothing_behind(blockout_dataset, tmp_path):
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    out = tmp_path / "run"
    r = _run(["eval", "--dataset", str(blockout_dataset.root), "--method", "blbf-candidates", "--sequences",
              str(empty), "--workers", "0", "--out", str(out)])
    _one_error(r, "holds no sequence", "no header")
    assert not out.exists()


def test_cli_report__empty_or_duplicated_episode_tables_are_one_line(blockout_dataset, tmp_path):
    run = tmp_path / "run"
    r = _run(["eval", "--dataset", str(blockout_dataset.root), "--method", "blbf-candidates", "-n", "2",
              "--workers", "0", "--set", "env.sim.mode=kinematic", "--out", str(run), "--no-progress"])
    assert r.exit_code == 0, r.output
    table = (run / "episodes.csv").read_text().splitlines()
    (run / "episodes.csv").write_text("\n".join(table + table[1:2]) + "\n")
    _one_error(_run(["report", str(run)]), "duplicate episodes")
    (run / "episodes.csv").write_text("")
    _one_error(_run(["report", str(run)]), "not an episode table")
    (run / "episodes.csv").write_text(table[0] + "\n")
    _one_error(_run(["report", str(run)]), "no episodes")


def test_cli_render__a_bad_size_is_one_line(tmp_path):
    _one_error(_run(["render", str(tmp_path), "--size", "10by10"]), "WIDTHxHEIGHT")
    _one_error(_run(["render", str(tmp_path), "--size", "0x10"]), "16..8192")


@pytest.mark.parametrize("args, needle", [
    (["--ray-address", "auto"], "--ray-address auto: only used with --backend ray"),
    (["--backend", "ray", "--workers", "4"], "--workers: not used with --backend ray"),
    (["--order", "lfss"], "--order lfss: a buffer ordering needs --buffer K > 1"),
    (["--sequences", "SEQ", "-n", "5"], "-n 5: not used with --sequences"),
])
def test_cli_eval__options_other_options_leave_unused_are_refused(blockout_dataset, tmp_path, args, needle):
    seq = tmp_path / "seq.jsonl"
    seq.write_text("")
    out = tmp_path / "run"
    r = _run(["eval", "--dataset", str(blockout_dataset.root), "--method", "blbf-candidates", "--out", str(out),
              *[str(seq) if a == "SEQ" else a for a in args]])
    _one_error(r, needle)
    assert len(r.output.strip().splitlines()) == 1 and not out.exists()


def test_cli_tune__set_env_sim_mode_is_honoured_not_overridden_by_the_flag_default(monkeypatch, tmp_path):
    import packbench.bench.tune as tune

    seen = {}

    def fake(cfg, out):
        seen["cfg"] = cfg
        raise ValueError("stop here")

    monkeypatch.setattr(tune, "tune_surface", fake)
    _one_error(_run(["tune", "--set", "env.sim.mode=full"]), "stop here")
    assert seen["cfg"].sim_mode == "full" and seen["cfg"].env == {"sim": {"mode": "full"}}
    _one_error(_run(["tune", "--sim-mode", "partial", "--set", "env.sim.mode=full"]),
               "--sim-mode partial contradicts --set env.sim.mode=full")
    _one_error(_run(["tune", "--sim-mode", "partial", "--set", "env.sim.mode=full"]), "contradicts --set env.sim.mode")


def test_cli_prepare__timeout_without_workers_is_refused(tmp_path):
    r = _run(["prepare", "blockout", "--workers", "0", "--timeout", "5", "--out", str(tmp_path / "d")])
    _one_error(r, "--timeout 5: needs --workers >= 1")
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("args, needle", [
    (["--set", "warmup_steps=10"], "--set warmup_steps=10: not used by this run: the teacher's demonstrations"),
    (["--set", "teacher=null", "--set", "margin=0.5"], "--set margin=0.5: not used by this run"),
    (["--set", "teacher=null", "--set", "demo_steps=100"], "--set demo_steps=100: not used by this run"),
    (["--workers", "2", "--set", "sync_envs=3"], "--set sync_envs=3: not used by this run"),
    (["--workers", "0", "--set", "env_kind=process"], "--set env_kind=process: not used by this run"),
    (["--set", "eval_episodes=0", "--set", "keep_evals=true"], "--set keep_evals=True: not used by this run"),
    (["--init-from", "INIT", "--set", "net.state_dim=64"], "--set net.state_dim=64: not used by this run: the network "
                                                        "keeps the widths of the init_from checkpoint"),
    (["--backend", "ray", "--workers", "0"], "--backend ray: not used by this run: workers 0 is the synchronous"),
    (["--set", "env.shapes.seed=1"], "env.shapes.seed=1: it sets the held-out split"),
])
def test_cli_train__settings_the_run_leaves_without_effect_are_refused(blockout_dataset, tmp_path, args, needle):
    init = tmp_path / "init.pt"
    init.write_bytes(b"")
    init.with_suffix(".json").write_text("{}")
    out = tmp_path / "run"
    r = _run(["train", "--dataset", str(blockout_dataset.root), "--steps", "10", "--out", str(out),
              *[str(init) if a == "INIT" else a for a in args]])
    _one_error(r, needle)
    assert not out.exists()


def test_cli_prepare__settings_the_recipe_does_not_read_are_refused(tmp_path):
    for args, needle in ((["blockout", "--set", "cut.n_pieces=8"], "the blockout recipe does not read cut.*"),
                         (["kitchen", "--set", "scale.mode=none"], "the kitchen recipe does not read scale.*"),
                         (["general", "--set", "blockout.cell_m=0.06"], "the general recipe does not read blockout.*"),
                         (["kitchen", "--limit", "5"], "--limit must be a multiple of 3"),
                         (["blockout", "--set", "decompose.timeout_s=5"], "CoACD's own time limit, used with "
                                                                            "--workers 0")):
        r = _run(["prepare", *args, "--no-progress", "--out", str(tmp_path / "d")])
        _one_error(r, needle)
        assert not (tmp_path / "d").exists()
