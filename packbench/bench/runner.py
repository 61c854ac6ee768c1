"""The benchmark runner (docs/method/protocol.md): every method on the same sequences, in parallel, resumable.

Layout of a run folder::

    sequences.jsonl     the test set (with its SHA-256 header)
    episodes.jsonl      one JSON record per finished episode, appended and fsynced
    episodes.csv        the per-episode table of every method in the folder (rewritten at the end)
    setup.json          what the episodes depend on (written first; see :func:`check_setup`)
    summary.{csv,md,tex}, run.json
    paired.{csv,md}     with two or more methods: each minus the best one, paired by sequence
                        (:func:`packbench.bench.report.write_paired`)
                        run.json records no machine paths: a dataset, test-set or checkpoint
                        path is written relative to the data root, or by its file name when it
                        lies outside it (``dataset_path`` is then null; the hashes beside
                        identify the content; see :func:`load_run_dataset`)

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
import weakref
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import packbench
from packbench._io import atomic_write_json, atomic_write_text
from packbench._progress import progress_bar
from packbench.config import ConfigError, RangeChecked, config_hash, to_dict
from packbench.env.episode import episode_seed, run_episode
from packbench.types import EpisodeResult, ItemSequence

__all__ = ["EvalConfig", "IncompleteRunError", "run_episode", "evaluate", "episode_seed", "load_episode_records",
           "check_setup", "is_failure", "run_hash", "build_methods"]


@dataclass(frozen=True)
class EvalConfig(RangeChecked):
    """One benchmark run.

    Attributes:
        dataset: prepared dataset name or folder.
        methods: method ids (``blbf``, ``random-candidate``, ``ours``, ...).
        order: buffer ordering for heuristics (``lfss``, ``random``, ``joint``; None = joint),
            checked on construction.
        buffer: K (1 = strictly online). None: ``env.buffer_size`` if given, else 1. The config
            keeps K here only: an ``env.buffer_size`` moves into this field (refused when both
            are given and differ).
        n: number of test sequences (ignored with ``sequences``); None: 2000 generated ones, or
            every instance of a known-optimum dataset (one with ``certificates.json``: its
            instances are the default test set, and an ``n`` above their count is refused).
        seed: master seed of the test set and of the episodes.
        sequences: a JSON-lines test set to use instead of generating one.
        generator: ``uniform`` / ``category`` (default by dataset).
        workers: worker processes (0 = in-process).
        backend: ``local`` or ``ray`` (checked on construction).
        ray_address: Ray cluster address (None = a local Ray instance).
        episode_timeout_s: wall-clock limit per episode.
        env: EnvConfig overrides (nested dict).
        checkpoint: checkpoint for ``ours`` (None = the shipped weights).
        weights: a transfer run: the shipped weights of this dataset name for the learned
            methods (``--weights general``), instead of the evaluated dataset's own; the
            environment takes the weights' settings where :func:`~packbench.learned.policy.transfer_weights`
            allows. Exclusive with ``checkpoint``.
        retries: times an episode whose worker crashed or timed out is played again.
    """

    dataset: str = "blockout"
    methods: tuple[str, ...] = ("blbf",)
    order: str | None = None
    buffer: int | None = None
    n: int | None = None
    seed: int = 0
    sequences: str | None = None
    generator: str | None = None
    workers: int = 2
    backend: Literal["local", "ray"] = "local"
    ray_address: str | None = None
    episode_timeout_s: float = 600.0
    env: dict = field(default_factory=dict)
    checkpoint: str | None = None
    weights: str | None = None
    retries: int = 2

    def __post_init__(self) -> None:
        super().__post_init__()  # backend
        if not isinstance(self.env, dict):
            raise ConfigError(f"EvalConfig.env: expected a mapping of EnvConfig settings, got {self.env!r}")
        env = dict(self.env)
        k_env = env.pop("buffer_size", None)
        if self.buffer is not None and k_env is not None and k_env != self.buffer:
            raise ConfigError(f"EvalConfig: env.buffer_size {k_env!r} contradicts buffer {self.buffer!r}; they are "
                              "one parameter (K): set one of them")
        object.__setattr__(self, "buffer", self.buffer if self.buffer is not None else 1 if k_env is None else k_env)
        object.__setattr__(self, "env", env)
        if self.order is not None:
            from packbench.baselines.ordering import ORDER_NAMES

            if self.order not in ORDER_NAMES:
                raise ConfigError(f"EvalConfig.order: {self.order!r} is not one of {', '.join(ORDER_NAMES)}")
        for name, value, lo in (("n", 1 if self.n is None else self.n, 1), ("buffer", self.buffer, 1),
                                ("workers", self.workers, 0), ("retries", self.retries, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < lo:
                raise ConfigError(f"EvalConfig.{name}: expected an integer >= {lo}, got {value!r}")
        if not (isinstance(self.episode_timeout_s, (int, float)) and self.episode_timeout_s > 0):
            raise ConfigError(f"EvalConfig.episode_timeout_s: expected seconds > 0, got {self.episode_timeout_s!r}")
        if not self.methods:
            raise ConfigError("EvalConfig.methods: give at least one method")
        if self.checkpoint is not None and self.weights is not None:
            raise ConfigError(f"checkpoint {self.checkpoint!r} and weights {self.weights!r}: give one; a checkpoint "
                              f"is a file, --weights NAME the shipped weights of dataset NAME")
        if self.sequences is not None and (self.env.get("shapes") or {}).get("subset", "all") != "all":
            raise ConfigError(f"shapes {self.env['shapes']['subset']!r}: not used with sequences {self.sequences!r} "
                              "(the file holds its sequences, whatever shapes they draw from; its header records "
                              "them); give one")


#: EvalConfig fields that do not change any episode (left out of the run's config hash)
_HASH_EXCLUDE = ("workers", "backend", "ray_address", "retries")

#: EvalConfig fields added after run folders were named by the hash: left out while unset, so a
#: run without them keeps its folder name (and resumes there)
_HASH_OMIT_UNSET = ("weights",)


def run_hash(cfg: EvalConfig) -> str:
    """The config hash that names a run's default folder and ``run.json``'s ``config_hash``."""
    d = to_dict(cfg)
    for key in _HASH_EXCLUDE:
        d.pop(key)
    for key in _HASH_OMIT_UNSET:
        if d.get(key) is None:
            d.pop(key)
    return config_hash(d)


# --------------------------------------------------------------------------- worker side
#: methods a worker process built, per core (``packbench.env.factory.make_core`` gives each
#: worker its core; the key adds the method id, order and checkpoint)
_METHODS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


#: the run settings a method may ask for in its ``run_settings`` (see ``baselines.base.Method``)
RUN_SETTINGS = ("order", "checkpoint", "env_config")


def make_method(method_id: str, dataset, env_cfg, order: str | None = None, checkpoint: str | None = None):
    """Instantiate a registered method for a run on ``dataset``.

    Args:
        method_id: registry id.
        dataset: the :class:`~packbench.datasets.store.PreparedDataset` it is evaluated on (a
            method tuned or trained per dataset picks its parameters from it).
        env_cfg: the environment config of the run.
        order: buffer ordering id (``lfss``, ``random``, ``joint``; None = joint).
        checkpoint: checkpoint path for a learned method (None = its shipped weights).

    The method receives the settings its class names in ``run_settings`` (any of
    :data:`RUN_SETTINGS`), by keyword. An ``order`` given to a method that does not name it is
    refused: such a method picks the buffered object itself (``ours``: π_s), and an ordering it
    would not use must not be recorded as the run's.

    Raises:
        ValueError: the class asks for a setting the runner does not have, ``order`` is
            given to a method that does not take it, or the method cannot act in
            ``env_cfg.action_space`` (:func:`~packbench.env.action_spaces.check_action_set`).
    """
    from packbench.baselines.ordering import make_order
    from packbench.env.action_spaces import check_action_set
    from packbench.registry import methods

    spec = methods.spec(method_id)
    factory = spec.load()
    wanted = tuple(getattr(factory, "run_settings", ()))
    unknown = [k for k in wanted if k not in RUN_SETTINGS]
    if unknown:
        raise ValueError(f"method {method_id!r} asks for run settings {unknown}; the runner has {list(RUN_SETTINGS)}")
    if order is not None and "order" not in wanted:
        raise ValueError(f"method {spec.id!r} does not take --order {order}: it picks the buffered object itself "
                         f"({spec.description}); --order is for the heuristics: evaluate {spec.name} without it")
    settings = {"order": make_order(order), "checkpoint": checkpoint, "env_config": env_cfg}
    method = methods.make(method_id, dataset=dataset, **{k: settings[k] for k in wanted})
    if env_cfg is not None:  # without an environment, the core checks when it observes
        check_action_set(spec.id, getattr(method, "action_set", None), env_cfg)
    return method


def _episode_task(core, method_id: str, order: str | None, checkpoint: str | None, seq_json: dict, seed: int,
                  timeout_s: float) -> dict:
    built = _METHODS.setdefault(core, {})
    key = (method_id, order, checkpoint)
    if key not in built:
        built[key] = make_method(method_id, core.dataset, core.cfg, order, checkpoint)
    res = run_episode(core, built[key], method_id, ItemSequence.from_json(seq_json), seed, timeout_s)
    return res.to_json()


def load_episode_records(path: Path) -> list[dict]:
    """Records of ``episodes.jsonl``; a torn last line (killed mid-write) is ignored.

    Raises:
        ValueError: naming the file and line, for any other line that is not JSON (a damaged
            file: skipping it would drop an episode from the tables without a word).
    """
    if not path.exists():
        return []
    out = []
    text = path.read_text()
    lines = text.splitlines()
    for lineno, line in enumerate(lines, 1):
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as exc:
            if not line.strip() or (lineno == len(lines) and not text.endswith("\n")):
                continue  # a blank line, or the torn last line of a write cut short
            raise ValueError(f"{path}:{lineno}: not an episode record ({exc.msg}); the file is damaged (only a "
                             f"torn last line is skipped): repair or remove that line") from None
    return out


# --------------------------------------------------------------------------- driver
#: test-set size when neither ``n`` nor the dataset sets one
DEFAULT_N = 2000


def _given_test_set(cfg: EvalConfig, ds, log=None) -> tuple[list[ItemSequence], str, str] | None:
    """The ``--sequences`` file's sequences (checked against ``ds``), a known-optimum dataset's instances, or None.

    A dataset with certificates (:mod:`packbench.build.certificate`) is evaluated on its own
    instances unless ``sequences`` or ``generator`` asks for others: the first ``n`` of them
    (all when ``n`` is None).

    Raises:
        ValueError: ``n`` exceeds the dataset's instances, or a cut dataset has no certificates.
    """
    from packbench.build.certificate import CERTIFICATES_FILE, has_certificates, is_cut_dataset, load_certificates
    from packbench.datasets.sequences import SequenceFileError, read_sequences_for, sequences_sha256

    if not cfg.sequences:
        if cfg.generator is not None:
            return None
        if not has_certificates(ds):
            if is_cut_dataset(ds):  # its pieces without their instances would be a different benchmark
                raise ValueError(f"{ds.root}: a cut dataset without {CERTIFICATES_FILE} (prepared without its "
                                 f"instances?); prepare it with `packbench prepare {ds.name}`")
            return None
        shapes = cfg.env.get("shapes")
        subset = shapes.get("subset", "all") if isinstance(shapes, dict) else "all"
        if subset != "all":
            raise ValueError(f"--shapes {subset}: {ds.root} is evaluated on its known-optimum instances, each cut "
                             f"from one container and using all of its pieces, so they cannot be drawn from a "
                             f"subset of the shapes; leave --shapes at all")
        seqs = load_certificates(ds)[0]
        if cfg.n is not None and cfg.n > len(seqs):
            raise ValueError(f"-n {cfg.n}: {ds.root} holds {len(seqs)} known-optimum instances; ask for "
                             f"{len(seqs)} or fewer, or prepare more (--set cut.n_instances=N)")
        seqs = seqs[: cfg.n] if cfg.n is not None else seqs
        return seqs, sequences_sha256(seqs), "test"
    seqs, sha, header = read_sequences_for(cfg.sequences, ds)
    if not seqs:
        raise SequenceFileError(f"{cfg.sequences}: holds no sequence; nothing to evaluate")
    split = header.get("split")
    if split not in (None, "test") and log is not None:
        log(f"{cfg.sequences}: sequences of the {split} split, not the test split: this run's tables are "
            f"{split} results (run.json records the split)")
    return seqs, sha, split or "test"


def known_optima(ds, seqs: list[ItemSequence]) -> dict[int, float] | None:
    """``{sequence_id: u*}`` when ``seqs`` are known-optimum instances of ``ds``, else None.

    They are when ``ds`` has certificates and every sequence is, item for item, the instance
    of its id (a ``--sequences`` file or a generator's sequences are not, and get no gap).
    """
    from packbench.build.certificate import has_certificates, load_certificates

    if not has_certificates(ds):
        return None
    inst, _, certs = load_certificates(ds)
    by_id = {s.sequence_id: s.items for s in inst}
    if not all(by_id.get(s.sequence_id) == s.items for s in seqs):
        return None
    return {s.sequence_id: float(certs[s.sequence_id]["u_star"]) for s in seqs}


def _test_set(cfg: EvalConfig, ds, out: Path, given: tuple | None, env_cfg) -> tuple[list[ItemSequence], str]:
    from packbench.datasets.sequences import generate_sequences, read_sequences, sequence_header, write_sequences
    from packbench.env.factory import make_generator

    path = out / "sequences.jsonl"
    if given is not None:
        seqs, sha, split = given
        if not path.exists():
            from packbench.build.certificate import INSTANCES_FILE

            write_sequences(path, seqs, {"dataset": ds.name, "dataset_content_hash": ds.content_hash, "split": split,
                                          "source": str(cfg.sequences or Path(ds.root) / INSTANCES_FILE)})
    elif path.exists():
        seqs, sha, header = read_sequences(path)
        if header.get("seed") != cfg.seed or len(seqs) != (cfg.n or DEFAULT_N):
            raise ValueError(f"{path}: holds {len(seqs)} sequences of seed {header.get('seed')}, but this run asks "
                             f"for {cfg.n or DEFAULT_N} of seed {cfg.seed}; use another --out")
    else:
        gen, gen_id = make_generator(ds, cfg.generator, shapes=env_cfg.shapes)
        seqs = generate_sequences(gen, cfg.n or DEFAULT_N, cfg.seed, "test")
        sha = write_sequences(path, seqs, sequence_header(ds, gen_id, cfg.seed, "test", shapes=env_cfg.shapes))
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
        old = saved["setup"]
        # a key the folder never recorded (added to the setup in a later version) is not checked;
        # the environment is compared field by field when the folder recorded it (env_config_diffs)
        skip = {"env_config", "env_config_hash"} if "env_config" in old else {"env_config"}
        diffs = [f"{k}: folder has {old[k]!r}, this run {v!r}" for k, v in setup.items()
                 if k not in skip and k in old and old[k] != v]
        if "env_config" in old and "env_config" in setup:
            diffs += env_config_diffs(old["env_config"], setup["env_config"])
        known = saved.get("methods", {})
        diffs += [f"{m}: its weights differ from those of the folder's {m} episodes" for m, ident in identities.items()
                  if m in known and known[m] != ident]
        if diffs:
            raise ValueError(f"{out}: holds episodes of another setup ({'; '.join(diffs)}); use another --out")
    methods = {**known, **identities}
    atomic_write_json(path, {"setup": setup, "methods": methods})
    return methods


def env_config_diffs(saved: dict, current: dict) -> list[str]:
    """How the environment of a run folder (``saved``, a plain EnvConfig dict) and this run's differ.

    A field this packbench has but the folder never recorded (added in a later version) must
    have the value the folder's episodes ran with: its default, or for a field that put a name
    and a new default on older behaviour, the old value (:data:`packbench.config.ENV_BEFORE_FIELD`).
    A field the folder recorded that no longer exists is a difference (its meaning moved: e.g.
    the bounds tolerance left ``sim`` for the environment with another value).
    """
    from packbench.config import ENV_BEFORE_FIELD, EnvConfig, flatten

    a, b, default = flatten(saved), flatten(current), {**flatten(to_dict(EnvConfig())), **ENV_BEFORE_FIELD}
    diffs = [f"env.{k}: folder has {a[k]!r}, this run {b[k]!r}" for k in a if k in b and a[k] != b[k]]
    diffs += [f"env.{k}: the folder's episodes ran with it ({a[k]!r}); this packbench has no such setting"
              for k in a if k not in b]
    diffs += [f"env.{k}: {b[k]!r}, but the folder's episodes ran before it existed (as with "
              f"{default.get(k)!r}; --set env.{k}={_cli_value(default.get(k))} continues them)"
              for k in b if k not in a and b[k] != default.get(k)]
    return diffs


def _cli_value(v) -> str:
    """``v`` as a ``--set`` value (booleans lower-case, as YAML reads them)."""
    return str(v).lower() if isinstance(v, bool) else str(v)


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


def is_failure(record: dict) -> bool:
    """True for a record that is not a result: the episode raised, crashed or ran out of time.

    Folders written before failures were kept apart hold such records in ``episodes.jsonl``
    (``termination`` ``"error: ..."``, utility 0); they are treated as missing, so a re-run
    plays them again.
    """
    term = str(record.get("termination", ""))
    return term.startswith("error") or term == "timeout"


def _clean_episodes(path: Path, log) -> list[dict]:
    """The result records of ``episodes.jsonl``, one per (method, sequence), failures dropped.

    Rewrites the file (atomically) when it held failure records or duplicates, saying so:
    duplicates come from a folder that two runs wrote at once before run folders were locked.
    """
    _drop_torn_tail(path)
    records = load_episode_records(path)
    kept: dict[tuple[str, int], dict] = {}
    n_fail = n_dup = n_diff = 0
    for r in records:
        key = (r["method"], int(r["sequence_id"]))
        if is_failure(r):
            n_fail += 1
        elif key in kept:
            n_dup += 1
            n_diff += (kept[key]["utility"], kept[key]["placements"]) != (r["utility"], r["placements"])
        else:
            kept[key] = r
    if n_fail or n_dup:
        atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in kept.values()))
        if n_dup:
            log(f"{path}: dropped {n_dup} duplicate episode record(s), written by two runs at once "
                f"({n_diff} of them with another outcome; the first record of each episode is kept)")
        if n_fail:
            log(f"{path}: {n_fail} failed episode(s) recorded by an older packbench are not results; "
                "running them again")
    return list(kept.values())


class IncompleteRunError(RuntimeError):
    """Some episodes of a run have no result after their retries.

    The run folder's tables are written over the sequences that every method finished, with
    each method's missing episodes in ``n_failed``; ``failures.jsonl`` lists them with their
    reasons. Re-running the same command into the folder retries them.

    Attributes:
        failures: one record per missing episode (method, sequence_id, kind, reason, attempts).
        episodes, summary: the tables as written.
    """

    def __init__(self, message: str, failures: list[dict], episodes, summary):
        super().__init__(message)
        self.failures, self.episodes, self.summary = failures, episodes, summary


def _lock(out: Path):
    """Hold the run folder's lock, or refuse: two runs appending to one folder corrupt it."""
    from filelock import FileLock, Timeout

    lock = FileLock(str(out / ".lock"))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise ValueError(f"{out}: another packbench eval is writing to this run folder (its lock {out / '.lock'} "
                         "is held); wait for it to finish or use another --out") from None
    return lock


def build_methods(cfg: EvalConfig, ds, log=None):
    """The run's environment and method objects, built as its episodes will use them.

    With ``cfg.weights`` the shipped weights of that dataset are resolved and the environment
    adapted to them (:func:`~packbench.learned.policy.transfer_weights`), each change logged.
    Building every method here makes a bad checkpoint, missing weights or an ordering a method
    does not take fail before any episode (``packbench experiment`` calls it for every cell
    before running the first).

    Args:
        cfg: the run.
        ds: its prepared dataset.
        log: receives the transfer notes (default: stderr).

    Returns:
        ``(method ids, env overrides, EnvConfig, checkpoint or None, transfer record or None,
        {method id: method object})``.

    Raises:
        ConfigError: a checkpoint or weights that no method takes.
        CheckpointError, RegistryError, ValueError: from the methods' construction.
    """
    from packbench.env.factory import env_config_for
    from packbench.registry import methods as registry

    log = log or (lambda m: print(m, file=sys.stderr))
    env_overrides = {**cfg.env, "buffer_size": cfg.buffer}
    method_ids = [registry.spec(m).id for m in cfg.methods]
    checkpoint, transfer = cfg.checkpoint, None
    if cfg.weights is not None:
        from packbench.learned.policy import transfer_weights

        stem, env_overrides, adapted = transfer_weights(cfg.weights, ds, env_overrides)
        checkpoint = str(stem)
        transfer = {"weights": cfg.weights, "checkpoint": stem.name, "adapted_env": adapted}
        for key, v in adapted.items():
            log(f"transfer: env.{key} {v['dataset']:.6g} (dataset {ds.name}'s) -> {v['weights']:.6g}, the value the "
                f"{cfg.weights} weights were trained with (every method of this run uses it; set --set "
                f"env.{key}=... to keep another, which the weights then refuse)")
        log(f"transfer: the learned methods use the shipped weights of dataset {cfg.weights!r} ({stem.name}) on "
            f"dataset {ds.name!r}" + ("" if adapted else "; no environment setting needed adapting"))
    env_cfg = env_config_for(ds, env_overrides)
    # construct once in the parent: a bad checkpoint fails before any work, and the setup guard
    # records the weights these very objects load
    built = {m: make_method(m, ds, env_cfg, cfg.order, checkpoint) for m in method_ids}
    for m, b in built.items():
        for note in getattr(b, "notes", ()):
            log(f"{m}: {note}")
    # a method reads the checkpoint when its class takes one and, where it says so, it loads
    # weights in this setting (pis-blbf only with a buffer: at K = 1 it is its heuristic)
    takes_checkpoint = [m for m, b in built.items() if "checkpoint" in getattr(type(b), "run_settings", ())
                        and getattr(b, "loads_weights", True)]
    if checkpoint is not None and not takes_checkpoint:
        what = f"checkpoint {cfg.checkpoint!r}" if cfg.weights is None else f"weights {cfg.weights!r}"
        raise ConfigError(f"{what}: none of the methods {', '.join(method_ids)} reads a "
                          f"checkpoint at K = {cfg.buffer} (a learned method such as 'ours' does; "
                          f"pis-blbf only with a buffer, --buffer K > 1)")
    return method_ids, env_overrides, env_cfg, checkpoint, transfer, built


def evaluate(cfg: EvalConfig, out_dir: str | Path, progress: bool = True, log=None):
    """Run every method on the same test set; write episodes, summary tables and ``run.json``.

    An episode whose worker crashed or that ran past its time limit is retried up to
    ``cfg.retries`` times; one that raised is not (it would raise again: episodes are
    deterministic). An episode still without a result is never averaged in: it is listed in
    ``failures.jsonl``, the tables cover the sequences every method finished, and
    :class:`IncompleteRunError` is raised after they are written.

    Returns:
        ``(episodes DataFrame, summary DataFrame)``.

    Raises:
        IncompleteRunError: some episodes have no result (see above).
        ValueError: the folder belongs to another setup, or another run holds its lock.
    """
    from packbench.datasets.sequences import shape_split_record
    from packbench.datasets.store import load_dataset

    log = log or (lambda m: print(m, file=sys.stderr))
    t0 = time.time()
    out = Path(out_dir).expanduser().resolve()
    ds = load_dataset(cfg.dataset)
    method_ids, env_overrides, env_cfg, checkpoint, transfer, built = build_methods(cfg, ds, log)
    given = _given_test_set(cfg, ds, log)  # read before anything is written: a bad file leaves no folder
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder; give --out a folder")
    out.mkdir(parents=True, exist_ok=True)
    lock = _lock(out)
    try:
        seqs, sha = _test_set(cfg, ds, out, given, env_cfg)
        # the content hash covers every file and number episodes depend on; the config hash (which
        # settings built the dataset) is in run.json, but a new unrelated prepare field must not
        # orphan a folder whose data did not change
        setup = {"dataset_content_hash": ds.content_hash, "env_config": to_dict(env_cfg),
                 "env_config_hash": config_hash(env_cfg), "sequences_sha256": sha, "seed": cfg.seed,
                 "buffer": cfg.buffer, "order": cfg.order, "episode_timeout_s": cfg.episode_timeout_s}
        setup["shapes"] = shape_split_record(ds, env_cfg.shapes)  # also in env_config; here with its names
        setup["transfer"] = transfer  # None: the learned methods' own (or --checkpoint's) weights
        folder_methods = list(check_setup(out, setup, {m: _method_identity(built[m]) for m in method_ids}))
        ep_path = out / "episodes.jsonl"
        done = {(r["method"], int(r["sequence_id"])) for r in _clean_episodes(ep_path, log)}
        todo = [((m, s.sequence_id), (m, cfg.order, checkpoint, s.to_json(),
                                      episode_seed(cfg.seed, s.sequence_id), cfg.episode_timeout_s))
                for s in seqs for m in method_ids if (m, s.sequence_id) not in done]  # interleaved: a
        # partial run holds every method on the same first sequences
        optima = known_optima(ds, seqs)
        failures = _play(cfg, todo, ep_path, env_overrides, progress, log, optima)
        return _write_tables(cfg, out, ds, env_cfg, seqs, sha, folder_methods, method_ids, failures,
                             len(todo), t0, transfer, optima)
    finally:
        lock.release()


def _play(cfg: EvalConfig, todo: list, ep_path: Path, env_overrides: dict, progress: bool, log,
          optima: dict[int, float] | None = None) -> dict:
    """Play ``todo``, appending each result to ``ep_path``; retry crashes and time-outs.

    With ``optima`` (``{sequence_id: u*}``), each record also gets ``u_star`` and ``opt_gap``.

    Returns:
        ``{(method, sequence_id): failure record}`` of the episodes left without a result.
    """
    from packbench._workers import TaskFailure

    bar = progress_bar(len(todo), progress, "episodes", "ep")
    failed: dict[tuple, dict] = {}

    def failure_of(key, record: dict) -> TaskFailure | None:
        if record["termination"] != "timeout":
            return None
        return TaskFailure(key, f"the episode ran past its limit of {cfg.episode_timeout_s:g} s", "timeout")

    def said(key, f: TaskFailure) -> str:
        return f"episode {key[0]} #{key[1]} failed ({f.kind}: {str(f.reason)[:200]})"

    def on_result(key, result):
        if isinstance(result, TaskFailure):
            failed[key] = {"method": key[0], "sequence_id": int(key[1]), "kind": result.kind,
                           "reason": str(result.reason)[:300], "attempts": result.attempts}
            log(said(key, result))
        else:
            if optima is not None:
                u_star = optima[int(result["sequence_id"])]
                result = {**result, "u_star": u_star, "opt_gap": (u_star - float(result["utility"])) / u_star}
            _append(ep_path, result)
        bar.update(1)

    retry = dict(retries=cfg.retries, failure_of=failure_of, on_retry=lambda k, f: log(said(k, f) + "; retrying"))
    task, init, init_args = "packbench.bench.runner:_episode_task", "packbench.env.factory:make_core", (
        cfg.dataset, env_overrides)
    if cfg.backend == "ray":
        from packbench.bench.ray_backend import run_ray

        run_ray(todo, on_result, init_args, cfg.ray_address, task_path=task, init_path=init, **retry)
    else:
        from packbench._workers import run_tasks

        run_tasks(task, todo, on_result, workers=cfg.workers,
                  timeout_s=cfg.episode_timeout_s * 1.5 + 60 if cfg.workers > 0 else None,
                  init_path=init, init_args=init_args, **retry)
    bar.close()
    return failed


def _write_tables(cfg: EvalConfig, out: Path, ds, env_cfg, seqs, sha: str, folder_methods: list[str],
                  method_ids: list[str], failed: dict, n_run: int, t0: float, transfer: dict | None = None,
                  optima: dict[int, float] | None = None):
    """Episode and summary tables over the complete sequences, ``failures.jsonl`` and ``run.json``.

    With ``optima`` (known-optimum instances), both tables carry the optimality gaps.
    """
    from packbench.bench.metrics import complete_sequences, episodes_to_frame, summarize, with_optimality_gaps
    from packbench.bench.report import write_paired, write_tables

    # The tables cover every method in the folder (earlier runs' too), in the order they joined it.
    records = [r for r in load_episode_records(out / "episodes.jsonl") if r["method"] in folder_methods]
    records.sort(key=lambda r: (folder_methods.index(r["method"]), int(r["sequence_id"])))
    df = episodes_to_frame([EpisodeResult.from_json(r) for r in records])
    if optima is not None:
        df = with_optimality_gaps(df, optima)
    atomic_write_text(out / "episodes.csv", df.to_csv(index=False))
    have = {(r["method"], int(r["sequence_id"])) for r in records}
    previous = _read_failures(out)
    failures = [failed.get((m, s.sequence_id)) or previous.get((m, s.sequence_id))
                or {"method": m, "sequence_id": s.sequence_id, "kind": "missing", "reason": "not run", "attempts": 0}
                for m in folder_methods for s in seqs if (m, s.sequence_id) not in have]
    if failures:
        atomic_write_text(out / "failures.jsonl", "".join(json.dumps(f) + "\n" for f in failures))
    else:
        (out / "failures.jsonl").unlink(missing_ok=True)
    complete, missing = complete_sequences(df, folder_methods)
    summary = None
    if not complete.empty:
        summary = summarize(complete, failed=missing)
        write_tables(summary, out)
        if complete["method"].nunique() > 1:  # every method against the best one, paired by sequence
            write_paired(complete, out, [str(summary["method"].iloc[0])])
    wall = round(time.time() - t0, 3)
    _write_run_json(cfg, out, ds, env_cfg, seqs, sha, method_ids, records, n_run, len(failures), wall, transfer)
    if failures:
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(Counter(f["kind"] for f in failures).items()))
        raise IncompleteRunError(
            f"{out}: {len(failures)} episode(s) have no result ({kinds}; see {out / 'failures.jsonl'}); "
            f"the tables cover the {complete['sequence_id'].nunique()} sequences every method finished. "
            "Re-run the same command to retry them", failures, df, summary)
    return df, summary


def _read_failures(out: Path) -> dict[tuple[str, int], dict]:
    return {(f["method"], int(f["sequence_id"])): f for f in load_episode_records(out / "failures.jsonl")}


#: EvalConfig fields that may hold a path (``dataset`` may also be a dataset name)
_PATH_FIELDS = ("dataset", "sequences", "checkpoint")


def _recorded_path(value: str) -> str:
    """A path as run.json records it, without this machine's folders.

    Relative to the data root, else ``packbench/...`` inside the installed package (e.g. shipped
    weights), else its file name only.
    """
    from packbench.paths import portable_path, relative_to_data_root

    return relative_to_data_root(value) or portable_path(value)


def _recorded_config(cfg: EvalConfig) -> dict:
    """``cfg`` as a dict with its paths made machine-independent (see :func:`_recorded_path`)."""
    from packbench.datasets.store import resolve_dataset_path

    d = to_dict(cfg)
    for key in _PATH_FIELDS:
        v = d.get(key)
        is_name = key == "dataset" and resolve_dataset_path(v) != Path(v).expanduser()  # resolved under the root
        if v is not None and not is_name:
            d[key] = _recorded_path(v)
    return d


def load_run_dataset(run_dir: str | Path):
    """The prepared dataset a run folder was played on, checked against its content hash.

    ``run.json``'s ``dataset_path`` is relative to the data root (an absolute path in folders
    written by older versions); a run on a dataset outside the data root recorded none, and the
    dataset is looked up by name under the data root.

    Raises:
        FileNotFoundError: no ``run.json``.
        DatasetError: the dataset is missing or unreadable.
        ValueError: the dataset found holds other content than the run was played on.
    """
    from packbench.datasets.store import load_dataset
    from packbench.paths import data_root

    path = Path(run_dir) / "run.json"
    run = json.loads(path.read_text())
    rel = run.get("dataset_path")
    ds = load_dataset(data_root() / rel if rel is not None else run["dataset"])
    if run.get("dataset_content_hash") not in (None, ds.content_hash):
        raise ValueError(f"{path}: played on dataset {run['dataset']!r} with content {run['dataset_content_hash']}, "
                         f"but {ds.root} holds content {ds.content_hash}; prepare that dataset again")
    return ds


def _folder_split(out: Path) -> str:
    """The split of the run folder's test set (``test`` unless a ``--sequences`` file said otherwise)."""
    try:
        with open(out / "sequences.jsonl") as f:
            header = json.loads(f.readline())
    except (OSError, json.JSONDecodeError):
        return "test"
    return str(header.get("split") or "test") if isinstance(header, dict) else "test"


def _write_run_json(cfg: EvalConfig, out: Path, ds, env_cfg, seqs, sha: str, method_ids: list[str],
                    records: list[dict], n_run: int, n_failed: int, wall: float, transfer: dict | None = None) -> None:
    from packbench.datasets.sequences import shape_split_record
    from packbench.paths import relative_to_data_root

    try:
        history = json.loads((out / "run.json").read_text()).get("history", [])
    except (FileNotFoundError, json.JSONDecodeError):
        history = []
    history.append({"methods": method_ids, "episodes_run": n_run, "episodes_failed": n_failed, "wall_time_s": wall,
                    "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    atomic_write_json(out / "run.json", {
        "config": _recorded_config(cfg), "config_hash": run_hash(cfg),
        "env_config": to_dict(env_cfg), "env_config_hash": config_hash(env_cfg),
        "dataset": ds.name, "dataset_path": relative_to_data_root(ds.root), "dataset_config_hash": ds.config_hash,
        "dataset_content_hash": ds.content_hash, "dataset_software": ds.software, "sequences_sha256": sha,
        "n_sequences": len(seqs), "sequences_split": _folder_split(out), "packbench_version": packbench.__version__,
        # which shapes the test set draws from, and whose weights the learned methods used
        "shapes": shape_split_record(ds, env_cfg.shapes), "transfer": transfer,
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count()},
        "wall_time_s": wall, "methods": method_ids,
        "table_methods": list(dict.fromkeys(r["method"] for r in records)),  # sorted in folder order
        "n_failed": n_failed,
        "history": history,  # every run into this folder: its methods, episodes and wall time
    })
