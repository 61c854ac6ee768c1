import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from packbench.cli import main


def test_cli__help_lists_commands_and_is_fast():
    r = CliRunner().invoke(main, ["--help"])
    assert r.exit_code == 0
    for cmd in ("prepare", "datasets", "sequences", "eval", "report", "render"):
        assert cmd in r.output
    out = subprocess.run([sys.executable, "-X", "importtime", "-c", "import packbench.cli"], capture_output=True,
                         text=True)
    imported = {line.rsplit("|", 1)[-1].strip() for line in out.stderr.splitlines() if "|" in line}
    assert "packbench.cli" in imported
    heavy = [m for m in ("torch", "pybullet", "coacd", "trimesh", "pandas", "numpy") if m in imported]
    assert heavy == []


def test_cli__prepare_blockout_then_info_json_and_cached_rerun():
    runner = CliRunner()
    r = runner.invoke(main, ["prepare", "blockout", "--workers", "0", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "kept poses      23" in r.output and "raw poses" in r.output
    r = runner.invoke(main, ["datasets", "info", "blockout", "--json"])
    info = json.loads(r.output)
    assert info["n_shapes"] == 8 and info["n_poses"] == 23 and info["n_rejected"] == 0
    assert info["container_m"] == [0.32, 0.32, 0.3]
    assert info["software"]["numpy"] == np.__version__ and "manifold3d" in info["software"]
    assert len(info["content_hash"]) == 16 and info["env_hints"] == {"dtheta": pytest.approx(np.pi / 2)}
    r = runner.invoke(main, ["prepare", "blockout", "--workers", "0", "--json"])
    assert json.loads(r.output)["n_reused"] == 8
    r = runner.invoke(main, ["datasets", "info", "blockout"])
    assert "l4" in r.output and "config_hash" in r.output


def test_cli__unknown_recipe_and_missing_dataset_are_clear_errors(tmp_path):
    runner = CliRunner()
    r = runner.invoke(main, ["prepare", "nope"])
    assert r.exit_code == 2 and "unknown dataset 'nope'" in r.output and "blockout-v2" in r.output
    r = runner.invoke(main, ["datasets", "info", str(tmp_path / "missing")])
    assert r.exit_code == 2 and "no dataset manifest" in r.output
    r = runner.invoke(main, ["prepare", "blockout", "--set", "dedup.pitch=3"])
    assert r.exit_code == 2 and "unknown key" in r.output


def test_cli__sequences_and_eval_end_to_end(tmp_path, monkeypatch, _packbench_home):
    runner = CliRunner()
    assert runner.invoke(main, ["prepare", "blockout", "--workers", "0", "--no-progress"]).exit_code == 0
    seq = tmp_path / "test.jsonl"
    r = runner.invoke(main, ["sequences", "blockout", "--n", "2", "--seed", "4", "--out", str(seq)])
    assert r.exit_code == 0 and "sha256" in r.output
    monkeypatch.chdir(tmp_path)
    r = runner.invoke(main, ["eval", "--dataset", "blockout", "--method", "blbf", "--method", "random-candidate",
                             "--sequences", str(seq), "--workers", "0", "--sim-mode", "kinematic", "--no-progress"])
    assert r.exit_code == 0, r.output
    out = Path(r.output.strip().splitlines()[-1].removeprefix("results in "))
    assert out.parent == _packbench_home / "runs" and out.name.startswith("blockout-")  # not ./runs
    assert not (tmp_path / "runs").exists()
    assert "blbf-v0" in r.output and (out / "summary.md").exists()
    run = json.loads((out / "run.json").read_text())
    assert (run["dataset_path"], run["config"]["sequences"]) == ("datasets/blockout-v2", "test.jsonl")
    assert (out / "paired.md").exists()  # eval pairs every method against the best one
    r = runner.invoke(main, ["report", str(out), "--against", "random-candidate"])
    assert r.exit_code == 0 and (out / "utility_distribution.png").exists()
    assert "Paired against random-candidate-v0" in r.output and "| blbf-v0 | 2 |" in r.output
    r = runner.invoke(main, ["report", str(out), "--against", "hm"])
    assert r.exit_code == 2 and "--against hm: not one method of the table (blbf-v0, random-candidate-v0)" in r.output
    # A run still going (no final table yet): the table of the sequences every method finished.
    lines = (out / "episodes.jsonl").read_text().splitlines()
    blbf_first = [ln for ln in lines if '"blbf-v0"' in ln][:1]
    (out / "episodes.csv").unlink()
    (out / "episodes.jsonl").write_text("\n".join([*[ln for ln in lines if '"blbf-v0"' not in ln], *blbf_first])
                                        + '\n{"method": "blbf-v0", "seq')  # and a torn last line
    r = runner.invoke(main, ["report", str(out)])
    assert r.exit_code == 0, r.output
    assert "no final table yet; this one covers the 1 sequence(s) every method has finished" in r.output
    # a finished table that a later run is adding episodes to: its records are newer, and they count
    (out / "episodes.csv").write_text("method,sequence_id,utility,n_packed\nblbf-v0,0,0.5,3\n")
    os.utime(out / "episodes.csv", (1, 1))
    r = runner.invoke(main, ["report", str(out)])
    assert r.exit_code == 0 and "no final table yet; this one covers the 1 sequence(s)" in r.output, r.output


def test_cli__checkpoint_takes_a_stem_and_names_a_missing_one(tmp_path, blockout_dataset):
    runner = CliRunner()
    r = runner.invoke(main, ["eval", "--method", "ours", "--checkpoint", str(tmp_path / "nope"), "-n", "1"])
    assert r.exit_code == 2 and "nope: no checkpoint there (nope.pt and nope.json missing)" in r.output
    (tmp_path / "ck.pt").write_bytes(b"x")
    r = runner.invoke(main, ["train", "--dataset", "blockout", "--init-from", str(tmp_path / "ck"), "--steps", "1"])
    assert r.exit_code == 2 and "ck.json missing" in r.output
    # A stem whose files exist passes the option check; the loader then judges the files themselves.
    (tmp_path / "ck.json").write_text("{}")
    r = runner.invoke(main, ["eval", "--dataset", str(blockout_dataset.root), "--method", "ours", "--checkpoint",
                             str(tmp_path / "ck"), "-n", "1", "--out", str(tmp_path / "run"), "--workers", "0"])
    assert r.exit_code == 2 and "ck.json: not a" in r.output


def test_cli__datasets_verify_exit_codes(blockout_dataset, tmp_path):
    import shutil

    runner = CliRunner()
    r = runner.invoke(main, ["datasets", "verify", str(blockout_dataset.root)])
    assert r.exit_code == 0 and r.output.strip() == f"ok: {blockout_dataset.root}: 8 object(s), every check passed"
    bad = tmp_path / "bad"
    shutil.copytree(blockout_dataset.root, bad)
    (bad / "parts" / "l4.obj").write_text("v 0 0\n")
    m = json.loads((bad / "manifest.json").read_text())
    m["objects"][0]["volume_m3"] *= 10
    (bad / "manifest.json").write_text(json.dumps(m))
    r = runner.invoke(main, ["datasets", "verify", str(bad)])
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and lines[-1] == f"error: {bad}: 4 problem(s) found in 8 object(s)"
    assert lines[0].startswith(f"{bad}/manifest.json: its entries no longer match the content hash")
    assert sum(line.startswith(f"{bad}/parts/l4.obj: ") for line in lines) == 2
    r = runner.invoke(main, ["datasets", "info", str(bad)])
    assert r.exit_code == 2 and "manifest.json: its entries no longer match" in r.output
    r = runner.invoke(main, ["datasets", "verify", str(tmp_path / "none")])
    assert r.exit_code == 2 and "no dataset manifest" in r.output


def test_cli__eval_weights_refusal_combos(blockout_dataset, tmp_path):
    from packbench.learned.policy import shipped_weights

    ds = str(blockout_dataset.root)
    r = CliRunner().invoke(main, ["eval", "--dataset", ds, "--method", "ours", "--weights", "general",
                                  "--checkpoint", str(shipped_weights()["blockout"]), "--out", str(tmp_path / "a")])
    assert r.exit_code == 2 and "give one" in r.output and not (tmp_path / "a").exists()
    r = CliRunner().invoke(main, ["eval", "--dataset", ds, "--method", "hm-candidates", "--weights", "general",
                                  "--out", str(tmp_path / "b")])
    assert r.exit_code == 2 and "none of the methods" in r.output
    r = CliRunner().invoke(main, ["eval", "--dataset", ds, "--method", "ours", "--weights", "cut16", "-n", "1",
                                  "--out", str(tmp_path / "c")])
    assert r.exit_code == 2 and "--weights cut16: no shipped weights" in r.output


def test_cli__sequences_unseen_shapes_and_refused_split_options(blockout_dataset, tmp_path):
    from packbench.datasets.sequences import read_sequences

    ds = str(blockout_dataset.root)
    out = tmp_path / "u.jsonl"
    r = CliRunner().invoke(main, ["sequences", ds, "-n", "3", "--shapes", "unseen", "--shape-seed", "2",
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output
    seqs, _, header = read_sequences(out)
    assert header["shapes"]["subset"] == "unseen" and header["shapes"]["seed"] == 2
    assert {it.object for s in seqs for it in s.items} <= set(header["shapes"]["held_out"])
    r = CliRunner().invoke(main, ["sequences", ds, "--shape-fraction", "0.3", "--out", str(tmp_path / "x.jsonl")])
    assert r.exit_code == 2 and "only with --shapes seen or unseen" in r.output
    r = CliRunner().invoke(main, ["eval", "--dataset", ds, "--method", "hm-candidates", "--sequences", str(out),
                                  "--shapes", "unseen"])
    assert r.exit_code == 2 and "--shapes unseen: not used with --sequences" in r.output


def test_cli__prepare_cut_writes_instances_and_eval_prints_optimality_gaps(tmp_path):
    runner = CliRunner()
    out = tmp_path / "cut"
    r = runner.invoke(main, ["prepare", "cut", "--workers", "0", "--limit", "1", "--set", "cut.n_pieces=3",
                             "--set", "cut.fill=0.5", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output.strip().splitlines()[-1])
    assert summary["n_shapes"] == 3 and summary["n_instances"] == 1 and summary["n_instances_dropped"] == 0
    assert (out / "instances.jsonl").is_file() and (out / "certificates.json").is_file()
    r = runner.invoke(main, ["eval", "--dataset", str(out), "--method", "blbf", "--workers", "0", "--no-progress",
                             "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    assert "opt-gap%" in r.output and "u*%" in r.output
    r = runner.invoke(main, ["eval", "--dataset", str(out), "--method", "blbf", "-n", "2", "--workers", "0",
                             "--out", str(tmp_path / "run2")])
    assert r.exit_code == 2 and "error: -n 2:" in r.output and "holds 1 known-optimum instances" in r.output
    r = runner.invoke(main, ["eval", "--dataset", str(out), "--method", "blbf", "--shapes", "unseen", "--workers",
                             "0", "--out", str(tmp_path / "run3")])
    assert r.exit_code == 2 and "--shapes unseen:" in r.output and "known-optimum instances" in r.output, r.output
