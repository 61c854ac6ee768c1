"""A failed episode is never a result: retried when the worker died, listed apart otherwise."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from packbench.baselines.heuristics import BLBF
from packbench.bench.runner import EvalConfig, IncompleteRunError, episode_seed, evaluate, load_episode_records
from packbench.registry import methods

_FAIL_SEED: set[int] = set()


class _FailsOnSomeSeeds(BLBF):
    """BLBF on candidates that raises in the episodes whose seed is in ``_FAIL_SEED``."""

    def __init__(self, **kwargs):
        super().__init__(action_set="candidates", **kwargs)

    def reset(self, seed=None):
        super().reset(seed)
        if seed in _FAIL_SEED:
            raise RuntimeError("simulated method failure")


if "failing-blbf-v0" not in methods:
    methods.register("failing-blbf-v0", _FailsOnSomeSeeds, "test: BLBF that raises on chosen seeds")


def _cfg(ds, **kw):
    base = dict(dataset=str(ds.root), methods=("blbf-candidates", "failing-blbf"), n=3, seed=5, workers=0,
                env={"sim": {"mode": "kinematic"}})
    return EvalConfig(**{**base, **kw})


def test_evaluate__a_raising_episode_is_listed_apart_and_retried_on_rerun(blockout_dataset, tmp_path):
    out = tmp_path / "run"
    _FAIL_SEED.add(episode_seed(5, 1))
    try:
        with pytest.raises(IncompleteRunError, match="1 episode"):
            evaluate(_cfg(blockout_dataset), out, progress=False)
    finally:
        _FAIL_SEED.clear()
    recs = load_episode_records(out / "episodes.jsonl")
    assert len(recs) == 5 and all(not r["termination"].startswith("error") for r in recs)
    (fail,) = load_episode_records(out / "failures.jsonl")
    assert (fail["method"], fail["sequence_id"], fail["kind"]) == ("failing-blbf-v0", 1, "error")
    summary = __import__("pandas").read_csv(out / "summary.csv").set_index("method")
    # both methods are summarised over the two sequences each finished; the failure is counted
    assert summary["n_episodes"].tolist() == [2, 2]
    assert summary.loc["failing-blbf-v0", "n_failed"] == 1 and summary.loc["blbf-candidates-v0", "n_failed"] == 0
    # the same command again plays only the missing episode, and the table is then complete
    df, summary = evaluate(_cfg(blockout_dataset), out, progress=False)
    assert len(df) == 6 and summary["n_failed"].tolist() == [0, 0]
    assert not (out / "failures.jsonl").exists()
    ours = df.set_index(["method", "sequence_id"])["utility"]
    assert ours["failing-blbf-v0"].tolist() == ours["blbf-candidates-v0"].tolist()  # same policy


def test_evaluate__old_error_records_and_duplicates_are_not_results(blockout_dataset, tmp_path):
    out = tmp_path / "run"
    cfg = _cfg(blockout_dataset, methods=("blbf-candidates",), n=2)
    clean, _ = evaluate(cfg, out, progress=False)
    lines = (out / "episodes.jsonl").read_text().splitlines()
    bad = dict(json.loads(lines[1]), utility=0.0, termination="error: crash: worker process died")
    # an older packbench's failure record for sequence 1, and sequence 0 written twice by two runs
    (out / "episodes.jsonl").write_text("\n".join([lines[0], lines[0], json.dumps(bad)]) + "\n")
    msgs = []
    df, summary = evaluate(cfg, out, progress=False, log=msgs.append)
    assert df["utility"].tolist() == clean["utility"].tolist()
    assert any("1 duplicate" in m for m in msgs) and any("failed episode" in m for m in msgs)
    assert len(load_episode_records(out / "episodes.jsonl")) == 2


def test_evaluate__refuses_a_folder_another_run_is_writing(blockout_dataset, tmp_path):
    from filelock import FileLock

    out = tmp_path / "run"
    out.mkdir()
    with FileLock(str(out / ".lock")):
        with pytest.raises(ValueError, match="another packbench eval is writing"):
            evaluate(_cfg(blockout_dataset, methods=("blbf-candidates",), n=1), out, progress=False)
    assert not (out / "episodes.jsonl").exists()


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except FileNotFoundError:
        return []


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="finds the worker through /proc")
def test_cli_eval__a_killed_worker_costs_a_retry_not_a_zero(blockout_dataset, tmp_path):
    """kill -9 of the real worker process mid-run: the episode is played again, the table is
    the one of an undisturbed run, and the exit status is 0."""
    args = [sys.executable, "-m", "packbench.cli", "eval", "--dataset", str(blockout_dataset.root), "--method",
            "blbf-candidates", "-n", "4", "--seed", "3", "--no-progress"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(args + ["--workers", "1", "--out", str(tmp_path / "killed")], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    deadline = time.monotonic() + 240
    while killed is None and proc.poll() is None and time.monotonic() < deadline:
        eps = tmp_path / "killed" / "episodes.jsonl"
        if eps.exists() and eps.read_text().count("\n") >= 1:
            workers = [c for c in _children(proc.pid)
                       if "spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes().decode(errors="replace")]
            if workers:
                killed = workers[0]
                os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    out, err = proc.communicate(timeout=300)
    assert killed is not None, "the run ended before a worker could be killed"
    assert proc.returncode == 0, err
    assert "failed (crash" in err and "retrying" in err
    ref = subprocess.run(args + ["--workers", "0", "--out", str(tmp_path / "ref")], env=env, capture_output=True,
                         text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr
    got = {r["sequence_id"]: r["utility"] for r in load_episode_records(tmp_path / "killed" / "episodes.jsonl")}
    want = {r["sequence_id"]: r["utility"] for r in load_episode_records(tmp_path / "ref" / "episodes.jsonl")}
    assert got == want and len(got) == 4
    assert (tmp_path / "killed" / "summary.csv").read_text() .split("\n")[1].split(",")[1] == \
        (tmp_path / "ref" / "summary.csv").read_text().split("\n")[1].split(",")[1]
