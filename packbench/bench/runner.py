"""The benchmark runner (SPEC §9): every method on the same sequences, in parallel, resumable.

Layout of a run folder::

    sequences.jsonl     the test set (with its SHA-256 header)
    episodes.jsonl      one JSON record per finished episode, appended and fsynced
    episodes.csv        the per-episode table of every method in the folder (rewritten at the end)
    setup.json          what the episodes depend on (written first; see :func:`check_setup`)
    summary.{csv,md,tex}, run.json

Re-running into the same folder skips the (method, sequence) pairs already in
``episodes.jsonl``; a killed run loses at most the episodes in flight. More methods may be
added to a finished folder (they run on the same sequences and join its tables), but a re-run whose environment,
test set, ordering or learned weights differ from the folder's is refused, so one table never
mixes episodes of two setups. Episodes run in
supervised worker processes (:mod:`packbench._workers`): a crash or a hung simulation costs one
episode, recorded with its reason. Each episode also has a wall-clock limit checked between
decisions (reason ``timeout``, utility so far).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import packbench
from packbench._io import atomic_write_json, atomic_write_text
from packbench._progress import progress_bar
from packbench.config import config_hash, to_dict
from packbench.types import EpisodeResult, ItemSequence

__all__ = ["EvalConfig", "run_episode", "evaluate", "episode_seed", "load_episode_records", "check_setup"]


@dataclass(frozen=True)
class EvalConfig:
    """One benchmark run.

    Attributes:
        dataset: prepared dataset name or folder.
        methods: method ids (``blbf``, ``random-candidate``, ``ours``, ...).
        order: buffer ordering for heuristics (``lfss``, ``random``, ``joint``; None = joint).
        buffer: K (1 = strictly online).
        n: number of test sequences (ignored with ``sequences``).
        seed: master seed of the test set and of the episodes.
        sequences: a JSON-lines test set to use instead of generating one.
        generator: ``uniform`` / ``category`` (default by dataset).
        workers: worker processes (0 = in-process).
        backend: ``local`` or ``ray``.
        ray_address: Ray cluster address (None = a local Ray instance).
        episode_timeout_s: wall-clock limit per episode.
        env: EnvConfig overrides (nested dict).
        checkpoint: checkpoint for ``ours`` (None = the shipped weights).
    """

    dataset: str = "blockout"
    methods: tuple[str, ...] = ("blbf",)
    order: str | None = None
    buffer: int = 1
    n: int = 2000
    seed: int = 0
    sequences: str | None = None
    generator: str | None = None
    workers: int = 2
    backend: str = "local"
    ray_address: str | None = None
    episode_timeout_s: float = 600.0
    env: dict = field(default_factory=dict)
    checkpoint: str | None = None


def episode_seed(seed: int, sequence_id: int) -> int:
    """Seed of one episode (point resampling, random methods); equal for every method."""
    return int(np.random.SeedSequence(int(seed), spawn_key=(99, int(sequence_id))).generate_state(1)[0])


def run_episode(core, method, method_id: str, sequence: ItemSequence, seed: int,
                timeout_s: float = float("inf")) -> EpisodeResult:
    """Play one episode of ``method`` on ``sequence`` in ``core`` (a :class:`PackingCore`)."""
    core.reset(sequence, seed=seed)
    method.reset(seed)
    times: list[float] = []
    t_start = time.perf_counter()
    reason = core.state.reason
    while not core.state.done:
        if time.perf_counter() - t_start > timeout_s:
            reason = "timeout"
            break
        t0 = time.perf_counter()
        obs = core.observe(method.action_set, with_points=getattr(method, "needs_points", False))
        if not any(c.mask.any() for c in obs.candidates_per_item):
            times.append(time.perf_counter() - t0)
            core.state.done, core.state.reason = True, "no_candidate"
            break
        slot, row = method.select(obs)
        times.append(time.perf_counter() - t0)
        core.commit(int(slot), int(row), obs)
    reason = core.state.reason or reason
    return EpisodeResult(
        method=method_id, sequence_id=sequence.sequence_id, utility=core.utility,
        n_packed=len(core.state.placements), product_utility=core.product_utility,
        decision_times=tuple(times), termination=reason, placements=tuple(core.state.placements),
        sim_mode=core.cfg.sim.mode, seed=seed,
    )


# --------------------------------------------------------------------------- worker side
_WORKER: dict[str, Any] = {}


def _init_worker(dataset: str, env_overrides: dict) -> None:
    from packbench.datasets.store import load_dataset
    from packbench.env.core import PackingCore
    from packbench.env.factory import env_config_for

    ds = load_dataset(dataset)
    _WORKER.clear()
    _WORKER.update(core=PackingCore(ds, env_config_for(ds, env_overrides)), methods={})


def make_method(method_id: str, order: str | None, checkpoint: str | None, env_cfg=None):
    """Instantiate a registered method (with an ordering policy for buffered heuristics)."""
    from packbench.baselines.ordering import make_order
    from packbench.registry import methods

    spec = methods.spec(method_id)
    kwargs: dict[str, Any] = {}
    if spec.name == "ours":
        kwargs.update(checkpoint=checkpoint, env_config=env_cfg)
    else:
        kwargs["order"] = make_order(order)
    return methods.make(method_id, **kwargs)


def _episode_task(method_id: str, order: str | None, checkpoint: str | None, seq_json: dict, seed: int,
                  timeout_s: float) -> dict:
    core = _WORKER["core"]
    key = (method_id, order, checkpoint)
    if key not in _WORKER["methods"]:
        _WORKER["methods"][key] = make_method(method_id, order, checkpoint, core.cfg)
    res = run_episode(core, _WORKER["methods"][key], method_id, ItemSequence.from_json(seq_json), seed, timeout_s)
    return _record(res)


def _record(res: EpisodeResult) -> dict:
    return {
        "method": res.method, "sequence_id": res.sequence_id, "utility": res.utility, "n_packed": res.n_packed,
        "product_utility": res.product_utility, "decision_times": list(res.decision_times),
        "termination": res.termination, "sim_mode": res.sim_mode, "seed": res.seed,
        "placements": [[p.object, p.pose, p.theta, p.x, p.y, p.z] for p in res.placements],
    }


def record_to_result(d: dict) -> EpisodeResult:
    from packbench.types import Placement

    return EpisodeResult(d["method"], int(d["sequence_id"]), float(d["utility"]), int(d["n_packed"]),
                         float(d["product_utility"]), tuple(d["decision_times"]), d["termination"],
                         tuple(Placement(*p) for p in d.get("placements", [])), d.get("sim_mode", "full"),
                         int(d.get("seed", -1)))


def load_episode_records(path: Path) -> list[dict]:
    """Records of ``episodes.jsonl``; a torn last line (killed mid-write) is ignored."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


# --------------------------------------------------------------------------- driver
def _test_set(cfg: EvalConfig, ds, out: Path) -> tuple[list[ItemSequence], str]:
    from packbench.datasets.sequences import (generate_sequences, read_sequences, read_sequences_for,
                                              sequence_header, write_sequences)
    from packbench.env.factory import make_generator

    path = out / "sequences.jsonl"
    if cfg.sequences:
        seqs, sha, header = read_sequences_for(cfg.sequences, ds)
        if not path.exists():
            write_sequences(path, seqs, {"dataset": ds.name, "source": str(cfg.sequences)})
    elif path.exists():
        seqs, sha, header = read_sequences(path)
        if header.get("seed") != cfg.seed or len(seqs) != cfg.n:
            raise ValueError(f"{path}: holds {len(seqs)} sequences of seed {header.get('seed')}, but this run asks "
                             f"for {cfg.n} of seed {cfg.seed}; use another --out")
    else:
        gen, gen_id = make_generator(ds, cfg.generator)
        seqs = generate_sequences(gen, cfg.n, cfg.seed, "test")
        sha = write_sequences(path, seqs, sequence_header(ds, gen_id, cfg.seed, "test"))
    for s in seqs:
        for it in s.items:
            ds.object(it.object)  # fail early, naming the object, if the set belongs elsewhere
    return seqs, sha


def _method_identity(method) -> str:
    """What besides its id a method's episodes depend on: its weights' hash if it is learned."""
    ident = getattr(method, "weights_identity", None)
    return ident() if callable(ident) else ""


def check_setup(out: Path, setup: dict, identities: dict[str, str]) -> dict[str, str]:
    """Refuse to add episodes to ``out`` under another setup; record this one in ``setup.json``.

    Args:
        out: the run folder.
        setup: episode-relevant settings (dataset and environment hashes, test-set hash, seed,
            buffer, ordering, episode limit).
        identities: ``{method id: weights hash}`` ("" for heuristics).

    Returns:
        ``{method id: weights hash}`` of every method in the folder, in the order they joined it.

    Raises:
        ValueError: naming each setting (or method's weights) that differs from the folder's.
    """
    path = out / "setup.json"
    known = {}
    if path.exists():
        saved = json.loads(path.read_text())
        # a key the folder never recorded (added to the setup in a later version) is not checked
        diffs = [f"{k}: folder has {saved['setup'][k]!r}, this run {v!r}" for k, v in setup.items()
                 if k in saved["setup"] and saved["setup"][k] != v]
        known = saved.get("methods", {})
        diffs += [f"{m}: its weights differ from those of the folder's {m} episodes" for m, ident in identities.items()
                  if m in known and known[m] != ident]
        if diffs:
            raise ValueError(f"{out}: holds episodes of another setup ({'; '.join(diffs)}); use another --out")
    methods = {**known, **identities}
    atomic_write_json(path, {"setup": setup, "methods": methods})
    return methods


def _drop_torn_tail(path: Path) -> None:
    """Cut a half-written last record (a kill mid-append) so new records start on a new line."""
    if not path.exists():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


def _append(path: Path, rec: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")
        f.flush()
        os.fsync(f.fileno())


def evaluate(cfg: EvalConfig, out_dir: str | Path, progress: bool = True, log=None):
    """Run every method on the same test set; write episodes, summary tables and ``run.json``.

    Returns:
        ``(episodes DataFrame, summary DataFrame)``.
    """
    from packbench.bench.metrics import episodes_to_frame, summarize
    from packbench.bench.report import write_tables
    from packbench.datasets.store import load_dataset
    from packbench.env.factory import env_config_for
    from packbench.registry import methods as registry

    log = log or (lambda m: print(m, file=sys.stderr))
    t0 = time.time()
    out = Path(out_dir).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(cfg.dataset)
    env_overrides = {**cfg.env, "buffer_size": cfg.buffer}
    env_cfg = env_config_for(ds, env_overrides)
    method_ids = [registry.spec(m).id for m in cfg.methods]
    # construct once in the parent: a bad checkpoint fails before any work, and the setup guard
    # records the weights these very objects load
    built = {m: make_method(m, cfg.order, cfg.checkpoint, env_cfg) for m in method_ids}
    seqs, sha = _test_set(cfg, ds, out)
    setup = {"dataset_config_hash": ds.config_hash, "dataset_content_hash": ds.content_hash,
             "env_config_hash": config_hash(env_cfg), "sequences_sha256": sha, "seed": cfg.seed, "buffer": cfg.buffer,
             "order": cfg.order, "episode_timeout_s": cfg.episode_timeout_s}
    folder_methods = list(check_setup(out, setup, {m: _method_identity(built[m]) for m in method_ids}))
    ep_path = out / "episodes.jsonl"
    _drop_torn_tail(ep_path)
    done = {(r["method"], int(r["sequence_id"])) for r in load_episode_records(ep_path)}
    todo = [((m, s.sequence_id), (m, cfg.order, cfg.checkpoint, s.to_json(), episode_seed(cfg.seed, s.sequence_id),
                                  cfg.episode_timeout_s))
            for s in seqs for m in method_ids if (m, s.sequence_id) not in done]  # interleaved: a partial
    # run holds every method on the same first sequences
    bar = progress_bar(len(todo), progress, "episodes", "ep")

    def on_result(key, result):
        from packbench._workers import TaskFailure

        if isinstance(result, TaskFailure):
            m, sid = key
            result = {"method": m, "sequence_id": sid, "utility": 0.0, "n_packed": 0, "product_utility": 0.0,
                      "decision_times": [], "termination": f"error: {result.kind}: {result.reason}"[:300],
                      "sim_mode": env_cfg.sim.mode, "seed": episode_seed(cfg.seed, sid), "placements": []}
            log(f"episode {key} failed: {result['termination']}")
        _append(ep_path, result)
        bar.update(1)

    if cfg.backend == "ray":
        from packbench.bench.ray_backend import run_ray

        run_ray(todo, on_result, cfg.dataset, env_overrides, cfg.ray_address)
    else:
        from packbench._workers import run_tasks

        run_tasks("packbench.bench.runner:_episode_task", todo, on_result, workers=cfg.workers,
                  timeout_s=cfg.episode_timeout_s * 1.5 + 60 if cfg.workers > 0 else None,
                  init_path="packbench.bench.runner:_init_worker", init_args=(cfg.dataset, env_overrides))
    bar.close()
    # The tables cover every method in the folder (earlier runs' too), in the order they joined it.
    records = [r for r in load_episode_records(ep_path) if r["method"] in folder_methods]
    records.sort(key=lambda r: (folder_methods.index(r["method"]), int(r["sequence_id"])))
    df = episodes_to_frame([record_to_result(r) for r in records])
    atomic_write_text(out / "episodes.csv", df.to_csv(index=False))
    summary = summarize(df)
    write_tables(summary, out)
    wall = round(time.time() - t0, 3)
    try:
        history = json.loads((out / "run.json").read_text()).get("history", [])
    except (FileNotFoundError, json.JSONDecodeError):
        history = []
    history.append({"methods": method_ids, "episodes_run": len(todo), "wall_time_s": wall,
                    "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    atomic_write_json(out / "run.json", {
        "config": to_dict(cfg), "config_hash": config_hash(cfg, exclude=("workers", "backend", "ray_address")),
        "env_config": to_dict(env_cfg), "env_config_hash": config_hash(env_cfg),
        "dataset": ds.name, "dataset_path": str(ds.root), "dataset_config_hash": ds.config_hash,
        "dataset_content_hash": ds.content_hash, "dataset_software": ds.software, "sequences_sha256": sha,
        "n_sequences": len(seqs), "packbench_version": packbench.__version__,
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count()},
        "wall_time_s": wall, "methods": method_ids,
        "table_methods": list(dict.fromkeys(r["method"] for r in records)),  # sorted in folder order
        "history": history,  # every run into this folder: its methods, episodes and wall time
    })
    return df, summary
