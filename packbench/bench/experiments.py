"""The method's experiments, one command each (``packbench experiment NAME --dataset D``).

An experiment is a list of :class:`Cell` s: eval runs (:func:`packbench.bench.runner.evaluate`)
of some methods under one setting, each in its own sub-folder of the experiment's run folder,
all on the same test sequences (same ``-n`` and ``--seed``)::

    <run folder>/                 default <data root>/runs/experiments/<name>-<dataset>-<hash>
        experiment.json           the experiment, its options and its cells (a re-run with
                                  other options is refused)
        cells/<cell>/             an eval run folder: resumable, with eval's setup guard
        table.{csv,md,tex}        the combined table (one row per cell and method)
        utility_vs_<x>.png        the sweep's plot (noise: σ, buffered: K)

Re-running the command resumes: each cell skips the episodes its folder already holds.

Experiments (defaults; ``--method`` replaces the method list):

* ``online``: the heuristics, ``surface-candidates`` and ``ours`` on one test set; the
  reference is the best heuristic.
* ``buffered``: K = 1, 3, 5, 10 for ``ours``, ``pis-blbf``, ``lfss-ours`` (they pick the object
  themselves) and :data:`BUFFER_HEURISTICS` with ``--order lfss`` and ``--order joint``; the
  reference of each row is the same method at K = 1.
* ``noise``: ``ours`` with point-cloud noise σ = 0, 1, 3, 5, 10% of each object's AABB
  diagonal (the environment's ``noise_sigma``, a fraction of the diagonal: 0, 0.01, 0.03,
  0.05, 0.10); the reference is the same method at σ = 0. The noise is on the observed point
  cloud only: a heuristic, which reads no cloud, scores the same at every σ.
* ``unseen``: a checkpoint trained on the seen shapes (``train --set env.shapes.subset=seen``)
  tested on the unseen shapes and on all shapes, beside two heuristics; the reference is the
  cell's best heuristic. The checkpoint must record that it was trained on the seen shapes of
  the same split. With ``--control`` (a checkpoint trained on all shapes of the dataset, e.g.
  its shipped weights ``packbench/learned/weights/<dataset>``, or one trained with the same
  recipe and budget) one more cell, ``unseen-control``, tests it on the same unseen shapes;
  its reference is the held-out policy there, so its Δ is what holding the shapes out cost.
* ``transfer``: ``ours`` with the shipped weights of each dataset (``eval --weights W``)
  against the dataset's heuristics (their best is the reference); with ``--checkpoint`` also
  with a checkpoint of your own (e.g. a policy trained on a subset of N shapes), the
  environment adapted to it as ``--weights`` adapts it (:func:`~packbench.learned.policy.transfer_env`).
* ``ablation``: the action-space variants :data:`ABLATION_METHODS` on one test set, one cell
  per action space (``ours-inline`` runs with ``env.action_space=inline``, and so on; other
  methods go to the ``candidates`` cell); the reference is ``ours`` in the candidates cell.

Paired differences: Δ = mean over the common sequences of (method − reference) utility, with
the 95% interval 1.96 · sd(Δ_i) / √n, when both cells hold the same test set.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from packbench._io import atomic_write_json, atomic_write_text
from packbench.config import ConfigError, RangeChecked, SimMode, config_hash, to_dict

__all__ = ["EXPERIMENTS", "HEURISTICS", "BUFFER_HEURISTICS", "ABLATION_METHODS", "NOISE_SIGMAS", "BUFFER_SIZES",
           "Cell", "ExperimentConfig", "ExperimentIncomplete", "experiment_cells", "run_experiment",
           "default_out", "OPTIONS_USED"]

#: the experiments ``packbench experiment`` runs
EXPERIMENTS = ("online", "buffered", "noise", "unseen", "transfer", "ablation")

#: the placement heuristics of the online table (resolution-complete set, then on the candidates)
HEURISTICS = ("random", "random-candidate", "ff", "mtpe", "hm", "blbf", "ff-candidates", "mtpe-candidates",
              "hm-candidates", "blbf-candidates")
#: the heuristics of the buffered table, each run with LFSS and with joint ordering
BUFFER_HEURISTICS = ("blbf", "blbf-candidates", "hm-candidates", "mtpe-candidates")
#: the buffered methods that pick the object themselves (no ``--order``)
BUFFER_LEARNED = ("ours", "pis-blbf", "lfss-ours")
#: the action-space ablation (SPEC §5): candidates, resolution-complete set, act-in-line,
#: act-on-orientation, act-on-heuristics
ABLATION_METHODS = ("ours", "ours-complete", "ours-inline", "ours-orientation", "ours-heuristics")
#: point noise of the noise sweep, as a fraction of each object's AABB diagonal (``env.noise_sigma``)
NOISE_SIGMAS = (0.0, 0.01, 0.03, 0.05, 0.10)
#: buffer sizes K of the buffered sweep
BUFFER_SIZES = (1, 3, 5, 10)
#: methods of the unseen-shape experiment besides the checkpoint's
UNSEEN_HEURISTICS = ("hm-candidates", "blbf-candidates")
#: the ``shapes`` column of the unseen experiment's control cell
CONTROL_SHAPES = "unseen (control: trained on all)"

#: the options (beyond -n, --seed, --workers, --sim-mode, --out) each experiment uses; any
#: other given is refused
OPTIONS_USED = {
    "online": ("methods", "checkpoint"),
    "buffered": ("methods", "checkpoint"),
    "noise": ("methods", "checkpoint"),
    "unseen": ("methods", "checkpoint", "shape_fraction", "shape_seed", "control"),
    "transfer": ("methods", "weights", "checkpoint"),
    "ablation": ("methods",),
}


@dataclass(frozen=True)
class ExperimentConfig(RangeChecked):
    """One experiment run.

    Attributes:
        name: one of :data:`EXPERIMENTS`.
        dataset: prepared dataset name or folder.
        n: test sequences per cell (2000: the protocol).
        seed: master seed of the test set and the episodes.
        workers: worker processes per cell (0 = in-process); not part of the run's identity.
        methods: method ids replacing the experiment's default list (transfer: the reference
            heuristics); None = the defaults.
        sim_mode: physics of every cell (None = full, the protocol).
        checkpoint: weights of the learned methods (unseen: required, trained on the seen shapes).
        weights: transfer: the datasets whose shipped weights ``ours`` uses (None = every one shipped).
        shape_fraction, shape_seed: unseen: the held-out split (None = 0.2 and 0, the defaults
            of ``env.shapes``); they must be the split the checkpoint was trained with.
        control: unseen: a checkpoint trained on all shapes, tested on the unseen ones as the
            held-out policy's control (None = no control cell).
        episode_timeout_s: wall-clock limit per episode.
    """

    name: str
    dataset: str = "blockout"
    n: int = 2000
    seed: int = 0
    workers: int = 2
    methods: tuple[str, ...] | None = None
    sim_mode: SimMode | None = None
    checkpoint: str | None = None
    weights: tuple[str, ...] | None = None
    shape_fraction: float | None = None
    shape_seed: int | None = None
    control: str | None = None
    episode_timeout_s: float = 600.0

    def __post_init__(self) -> None:
        super().__post_init__()  # sim_mode
        if self.name not in EXPERIMENTS:
            raise ConfigError(f"experiment {self.name!r}: unknown; known: {', '.join(EXPERIMENTS)}")
        used = OPTIONS_USED[self.name]
        for key in ("methods", "checkpoint", "weights", "shape_fraction", "shape_seed", "control"):
            if getattr(self, key) is not None and key not in used:
                raise ConfigError(f"{key} {getattr(self, key)!r}: not used by the {self.name} experiment "
                                  f"(it uses {', '.join(used)})")
        if self.name == "unseen" and self.checkpoint is None:
            raise ConfigError(f"the unseen experiment needs --checkpoint: the policy trained on the seen shapes "
                              f"(`packbench train --dataset {self.dataset} --set env.shapes.subset=seen`), which it "
                              f"tests on the unseen shapes and on all")
        if self.methods is not None and not self.methods:
            raise ConfigError("methods: give at least one")


@dataclass(frozen=True)
class Cell:
    """One eval run of an experiment.

    Attributes:
        key: its sub-folder name under ``cells/`` (e.g. ``sigma-0.03``, ``K5-lfss``).
        methods: the method ids it evaluates.
        setting: the table columns that tell this cell from the others (e.g. ``{"K": 5, "order": "lfss"}``).
        buffer, order, env, checkpoint, weights: the EvalConfig fields of the run.
    """

    key: str
    methods: tuple[str, ...]
    setting: dict = field(default_factory=dict)
    buffer: int = 1
    order: str | None = None
    env: dict = field(default_factory=dict)
    checkpoint: str | None = None
    weights: str | None = None


class ExperimentIncomplete(RuntimeError):
    """Some cells have episodes without a result; the table covers what finished. Re-run to retry."""


def _is_learned(method_id: str) -> bool:
    """Whether a registered method loads learned weights (takes a checkpoint); heuristics do not."""
    from packbench.registry import methods

    return "checkpoint" in getattr(methods.spec(method_id).load(), "run_settings", ())


def _weights_need_buffer(method_id: str) -> bool:
    """Whether a learned method reads its weights only with a buffer (``pis-blbf``: π_s picks the object)."""
    from packbench.registry import methods

    return bool(getattr(methods.spec(method_id).load(), "weights_need_buffer", False))


def _shipped() -> list[str]:
    from packbench.learned.policy import shipped_weights

    return list(shipped_weights(ablations=False))  # transfer: the candidate-set weights


def experiment_cells(cfg: ExperimentConfig) -> list[Cell]:
    """The cells of an experiment, in table order.

    Args:
        cfg: the experiment.

    Raises:
        ConfigError: transfer without any shipped weights.
        RegistryError: a method id that is not registered (its message lists the known ones).
    """
    from packbench.registry import methods as registry

    name, given = cfg.name, cfg.methods
    for m in given or ():
        registry.spec(m)  # an unknown id fails here, before any cell runs
    if name == "online":
        return [Cell("online", tuple(given or (*HEURISTICS, "surface-candidates", "ours")), {},
                     checkpoint=cfg.checkpoint)]
    if name == "ablation":  # one cell per action space: each variant acts in its own env.action_space
        by_space: dict[str, list[str]] = {}
        for m in given or ABLATION_METHODS:
            space = registry.spec(m).kwargs.get("action_space") or "candidates"
            by_space.setdefault(space, []).append(m)
        return [Cell(space, tuple(ms), {"action_space": space},
                     env={} if space == "candidates" else {"action_space": space})
                for space, ms in sorted(by_space.items(), key=lambda kv: kv[0] != "candidates")]
    if name == "noise":
        methods = tuple(given or ("ours",))
        return [Cell(f"sigma-{s:g}", methods, {"sigma": s}, env={"noise_sigma": s}, checkpoint=cfg.checkpoint)
                for s in NOISE_SIGMAS]
    if name == "buffered":
        methods = tuple(given or (*BUFFER_LEARNED, *BUFFER_HEURISTICS))
        learned = tuple(m for m in methods if _is_learned(m))
        heuristics = tuple(m for m in methods if m not in learned)
        # without a buffer pis-blbf is its heuristic and reads no weights: K1 gets the checkpoint
        # only when one of its methods reads it there
        reads_at_k1 = any(_is_learned(m) and not _weights_need_buffer(m) for m in methods)
        cells = [Cell("K1", methods, {"K": 1, "order": "-"}, checkpoint=cfg.checkpoint if reads_at_k1 else None)]
        for k in BUFFER_SIZES[1:]:
            if learned:
                cells.append(Cell(f"K{k}", learned, {"K": k, "order": "-"}, buffer=k, checkpoint=cfg.checkpoint))
            for order in ("lfss", "joint") if heuristics else ():
                cells.append(Cell(f"K{k}-{order}", heuristics, {"K": k, "order": order}, buffer=k, order=order))
        return cells
    if name == "unseen":
        methods = tuple(given or ("ours", *UNSEEN_HEURISTICS))
        split = {"subset": "unseen", "fraction": 0.2 if cfg.shape_fraction is None else cfg.shape_fraction,
                 "seed": 0 if cfg.shape_seed is None else cfg.shape_seed}
        cells = [Cell("unseen", methods, {"shapes": "unseen"}, env={"shapes": split}, checkpoint=cfg.checkpoint),
                 Cell("all", methods, {"shapes": "all"}, checkpoint=cfg.checkpoint)]
        if cfg.control is not None:
            learned = tuple(m for m in methods if _is_learned(m))
            if not learned:
                raise ConfigError(f"--control {cfg.control}: no learned method in the experiment's list to run it "
                                  f"with ({', '.join(methods)})")
            cells.append(Cell("unseen-control", learned, {"shapes": CONTROL_SHAPES}, env={"shapes": split},
                              checkpoint=cfg.control))
        return cells
    # transfer
    have = _shipped()
    weights = list(cfg.weights) if cfg.weights is not None else have
    if not weights:
        raise ConfigError("transfer: no shipped weights to transfer (packbench/learned/weights/ holds none)")
    unknown = [w for w in weights if w not in have]
    if unknown:
        raise ConfigError(f"--weights {unknown[0]}: no shipped weights of dataset {unknown[0]!r} (have: "
                          f"{', '.join(have) or 'none'})")
    reference = tuple(given or (*HEURISTICS, "surface-candidates"))
    learned = [m for m in reference if _is_learned(m)]
    if learned:
        raise ConfigError(f"--method {learned[0]}: the transfer experiment's --method lists the reference "
                          "heuristics; the learned policy runs with each --weights")
    cells = [Cell("heuristics", reference, {"weights": "-"}),
             *(Cell(f"weights-{w}", ("ours",), {"weights": w}, weights=w) for w in weights)]
    if cfg.checkpoint is not None:
        cells.append(_checkpoint_transfer_cell(cfg))
    return cells


def _checkpoint_transfer_cell(cfg: ExperimentConfig) -> Cell:
    """The transfer cell of ``--checkpoint``: ``ours`` with it, the environment adapted to it.

    Its ``weights`` column names the checkpoint's training data, e.g. ``checkpoint: general,
    97 of 973 shapes`` (from the checkpoint's record).
    """
    from packbench.datasets.store import load_dataset
    from packbench.learned.checkpoint import read_checkpoint_meta
    from packbench.learned.policy import transfer_env

    extra = read_checkpoint_meta(cfg.checkpoint).get("extra", {})
    label = f"checkpoint: {extra.get('dataset', Path(cfg.checkpoint).name)}"
    shapes, n_all = extra.get("shapes") or {}, len(extra.get("dataset_objects") or ())
    if shapes.get("subset", "all") != "all":
        label += f", {shapes['n_shapes']} of {n_all} shapes" if n_all else f", {shapes['n_shapes']} shapes"
    env, _ = transfer_env(cfg.checkpoint, load_dataset(cfg.dataset), {})
    return Cell("checkpoint", ("ours",), {"weights": label}, env=env, checkpoint=cfg.checkpoint)


def _identity(cfg: ExperimentConfig) -> dict:
    """What the experiment's episodes depend on (its folder's identity): every field but ``workers``.

    ``control`` counts only when given, so folders written before it existed keep their identity.
    """
    d = to_dict(cfg)
    d.pop("workers")
    if d.get("control") is None:
        d.pop("control", None)
    return d


def default_out(cfg: ExperimentConfig) -> Path:
    """``<data root>/runs/experiments/<name>-<dataset>-<hash>``."""
    from packbench.paths import data_root

    tag = f"{cfg.name}-{Path(cfg.dataset).name}-{config_hash(_identity(cfg))[:8]}"
    return data_root() / "runs" / "experiments" / tag


def _eval_config(cfg: ExperimentConfig, cell: Cell):
    from packbench.bench.runner import EvalConfig

    env = dict(cell.env)
    if cfg.sim_mode is not None:
        env["sim"] = {"mode": cfg.sim_mode}
    return EvalConfig(dataset=cfg.dataset, methods=cell.methods, order=cell.order, buffer=cell.buffer, n=cfg.n,
                      seed=cfg.seed, workers=cfg.workers, episode_timeout_s=cfg.episode_timeout_s, env=env,
                      checkpoint=cell.checkpoint, weights=cell.weights)


def _check_unseen_checkpoint(cfg: ExperimentConfig, ds) -> None:
    """Refuse a checkpoint that does not record training on the seen shapes of this split."""
    from packbench.config import ShapeSplitConfig
    from packbench.datasets.sequences import shape_split_record
    from packbench.learned.checkpoint import read_checkpoint_meta

    split = ShapeSplitConfig("seen", 0.2 if cfg.shape_fraction is None else cfg.shape_fraction,
                             0 if cfg.shape_seed is None else cfg.shape_seed)
    want = shape_split_record(ds, split)
    got = read_checkpoint_meta(cfg.checkpoint).get("extra", {}).get("shapes")
    how = (f"train it with `packbench train --dataset {ds.name} --set env.shapes.subset=seen --set "
           f"env.shapes.fraction={split.fraction:g} --set env.shapes.seed={split.seed}`")
    if not isinstance(got, dict):
        raise ConfigError(f"--checkpoint {cfg.checkpoint}: records no training shapes, so it cannot be shown to "
                          f"have been trained on the seen shapes only; {how}")
    if got.get("subset") != "seen" or got.get("held_out") != want["held_out"]:
        raise ConfigError(f"--checkpoint {cfg.checkpoint}: trained on the {got.get('subset')} shapes (held out: "
                          f"{got.get('held_out', [])}), not on the seen shapes of this split (held out: "
                          f"{want['held_out']}); {how}, or give the split it used (--shape-fraction, --shape-seed)")


def _check_unseen_control(cfg: ExperimentConfig, ds) -> None:
    """Refuse a control checkpoint that records training on a subset of the shapes or on another dataset."""
    from packbench.learned.checkpoint import read_checkpoint_meta

    extra = read_checkpoint_meta(cfg.control).get("extra", {})
    shapes = extra.get("shapes") if isinstance(extra.get("shapes"), dict) else {}
    if shapes.get("subset", "all") != "all":
        raise ConfigError(f"--control {cfg.control}: trained on the {shapes['subset']} shapes (held out: "
                          f"{shapes.get('held_out', [])}); the control is a policy trained on all shapes")
    trained_on = extra.get("dataset")
    if trained_on is not None and trained_on != ds.name:
        raise ConfigError(f"--control {cfg.control}: trained on dataset {trained_on!r}, not {ds.name!r}; the control "
                          f"is a policy trained on all shapes of {ds.name!r} (its shipped weights, or `packbench "
                          f"train --dataset {ds.name}` with the held-out policy's recipe)")


def _portable(d: dict) -> dict:
    """``d`` with its dataset and checkpoint paths as run.json records them (no machine folders)."""
    from packbench.bench.runner import _recorded_path
    from packbench.datasets.store import resolve_dataset_path

    d = dict(d)
    for key in ("checkpoint", "control"):
        if d.get(key) is not None:
            d[key] = _recorded_path(d[key])
    v = d.get("dataset")
    if v is not None and resolve_dataset_path(v) == Path(v).expanduser():  # a folder, not a name
        d["dataset"] = _recorded_path(v)
    return d


def run_experiment(cfg: ExperimentConfig, out: str | Path | None = None, progress: bool = True, log=None) -> dict:
    """Run (or resume) every cell of an experiment and write the combined table and plot.

    Every cell's methods are built before the first episode, so missing weights or an
    unregistered method fail before any work.

    Returns:
        ``{"out": folder, "rows": combined rows, "paths": {"csv"|"md"|"tex"|"plot": path}}``.

    Raises:
        ConfigError: the folder holds an experiment with other options; a bad checkpoint.
        ExperimentIncomplete: some episodes have no result (after the table is written).
        RegistryError, CheckpointError, DatasetError, ValueError: from the cells' set-up.
    """
    from packbench.bench.runner import IncompleteRunError, build_methods, evaluate
    from packbench.datasets.store import load_dataset

    log = log or (lambda m: print(m, file=sys.stderr))
    ds = load_dataset(cfg.dataset)
    cells = experiment_cells(cfg)
    if cfg.name == "unseen":
        _check_unseen_checkpoint(cfg, ds)
        if cfg.control is not None:
            _check_unseen_control(cfg, ds)
    for cell in cells:  # preflight: every method of every cell can be built
        build_methods(_eval_config(cfg, cell), ds, log=lambda m: None)
    out = Path(out).expanduser().resolve() if out is not None else default_out(cfg)
    record = {"experiment": cfg.name, "config": _portable(_identity(cfg)), "dataset_content_hash": ds.content_hash,
              "cells": [_portable(to_dict(c)) for c in cells]}
    path = out / "experiment.json"
    if path.exists():
        saved = json.loads(path.read_text())
        if {k: saved.get(k) for k in record} != record:
            raise ConfigError(f"{out}: holds the {saved.get('experiment')} experiment with other options or cells "
                              f"({path}); use another --out")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, {**record, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    incomplete = []
    for i, cell in enumerate(cells, 1):
        env = f"; env {json.dumps(cell.env, sort_keys=True)}" if cell.env else ""  # e.g. Δθ a checkpoint needs
        log(f"[experiment {cfg.name}] cell {i}/{len(cells)}: {cell.key} ({', '.join(cell.methods)}{env})")
        try:
            evaluate(_eval_config(cfg, cell), out / "cells" / cell.key, progress=progress, log=log)
        except IncompleteRunError as exc:
            incomplete.append(cell.key)
            log(str(exc))
    rows = combine(cfg.name, cells, out)
    paths = write_experiment_tables(cfg.name, rows, out)
    if cfg.name == "buffered":
        paths.update(write_buffered_extras(cells, out))
    if incomplete:
        raise ExperimentIncomplete(f"{out}: cells {', '.join(incomplete)} have episodes without a result; the "
                                   "table covers the sequences they finished. Re-run the same command to retry them")
    return {"out": out, "rows": rows, "paths": paths}


# --------------------------------------------------------------------------- the combined table
def _cell_frame(folder: Path):
    """The episodes of a cell folder every method finished, and its test set's SHA-256."""
    import pandas as pd

    from packbench.bench.metrics import complete_sequences

    df = pd.read_csv(folder / "episodes.csv")
    run = json.loads((folder / "run.json").read_text())
    complete, missing = complete_sequences(df, run["table_methods"]) if len(df) else (df, {})
    return complete, missing, run["sequences_sha256"]


def _reference(name: str, cells: list[Cell], summaries: dict) -> dict:
    """``{(cell key, method): (reference cell key, reference method)}`` for the paired differences."""
    from packbench.registry import methods as registry

    ref = {}
    first = cells[0].key
    for cell in cells:
        for m in summaries.get(cell.key, {}):
            if name in ("noise", "buffered"):
                ref[(cell.key, m)] = (first, m)
            elif cell.key == "unseen-control":  # the all-shapes policy against the held-out one, same shapes
                ref[(cell.key, m)] = ("unseen", m) if m in summaries.get("unseen", {}) else None
            elif name == "ablation":  # ours in the candidate set, paired across the spaces' cells
                base = next((x for x in summaries.get("candidates", {}) if registry.spec(x).name == "ours"), None)
                ref[(cell.key, m)] = ("candidates", base) if base else None
            else:  # online, unseen: the cell's best heuristic; transfer: the heuristics cell's best
                where = "heuristics" if name == "transfer" else cell.key
                heur = {x: r for x, r in summaries.get(where, {}).items() if not _is_learned(x)}
                best = max(heur, key=lambda x: (heur[x]["utility_mean"], x)) if heur else None
                ref[(cell.key, m)] = (where, best) if best else None
    return ref


def combine(name: str, cells: list[Cell], out: Path) -> list[dict]:
    """One row per (cell, method) with its utility and the paired difference to its reference.

    Row keys: the cell's setting columns, ``method``, ``utility_mean``, ``utility_ci95``,
    ``n_episodes``, ``n_failed``, ``decision_time_s``, ``reference`` (``method@cell`` or ""),
    ``diff_mean``, ``diff_ci95`` (fractions of the container volume; NaN for the reference
    itself, without one, or when the two cells hold different test sets).
    """
    from packbench.bench.metrics import paired_difference, summarize

    frames, summaries, shas = {}, {}, {}
    for cell in cells:
        folder = out / "cells" / cell.key
        if not (folder / "episodes.csv").exists():
            continue
        complete, missing, sha = _cell_frame(folder)
        if complete.empty:
            continue
        summary = summarize(complete, failed=missing)
        frames[cell.key], shas[cell.key] = complete, sha
        summaries[cell.key] = {r["method"]: r for r in summary.to_dict("records")}
    refs = _reference(name, cells, summaries)
    rows = []
    for cell in cells:
        for m, r in summaries.get(cell.key, {}).items():
            row = {**cell.setting, "method": m, "utility_mean": r["utility_mean"], "utility_ci95": r["utility_ci95"],
                   "n_episodes": r["n_episodes"], "n_failed": r["n_failed"], "decision_time_s": r["decision_time_s"],
                   "reference": "", "diff_mean": float("nan"), "diff_ci95": float("nan")}
            ref = refs.get((cell.key, m))
            if ref is not None and ref != (cell.key, m) and ref[0] in frames and shas[ref[0]] == shas[cell.key]:
                a = frames[cell.key]
                b = frames[ref[0]]
                ua = a[a["method"] == m].set_index("sequence_id")["utility"]
                ub = b[b["method"] == ref[1]].set_index("sequence_id")["utility"]
                row["reference"] = f"{ref[1]}@{ref[0]}"
                row["diff_mean"], row["diff_ci95"], _ = paired_difference(ua, ub)
            elif ref == (cell.key, m):
                row["reference"] = "(reference)"
            rows.append(row)
    return rows


def write_buffered_extras(cells: list[Cell], out: Path) -> dict[str, Path]:
    """The buffered experiment's comparisons at each K and what each ordering packs.

    ``pairs.csv|md``: at every K > 1, each method (heuristics per ordering) against ``ours`` at
    the same K, paired over the sequences both finished (all cells share one test set), in
    utility points with a 95% interval. ``ordering.csv|md``: :mod:`packbench.bench.picks` per
    method and K; ``pick_rank.png`` at the largest K.

    Returns:
        The paths written (none before a cell has finished a sequence; no pairs without ``ours``).
    """
    import dataclasses

    import pandas as pd

    from packbench.bench.metrics import paired_difference
    from packbench.bench.picks import pick_summary, picks_frame, plot_pick_ranks
    from packbench.bench.runner import load_episode_records
    from packbench.registry import methods as registry
    from packbench.types import EpisodeResult

    series, results = {}, {}  # (K, label) -> utility per sequence; K -> labelled episode results
    ours = {}  # K -> ours' label
    for cell in cells:
        folder = out / "cells" / cell.key
        if not (folder / "episodes.csv").exists():
            continue
        k, order = int(cell.setting["K"]), cell.setting.get("order", "-")
        complete, _, _ = _cell_frame(folder)
        done = set(complete["sequence_id"])
        for m, g in complete.groupby("method", sort=False):
            label = m if order == "-" else f"{m} ({order})"
            series[(k, label)] = g.set_index("sequence_id")["utility"]
            if registry.spec(m).name == "ours":
                ours[k] = label
        for r in load_episode_records(folder / "episodes.jsonl"):
            if "error" not in r and int(r["sequence_id"]) in done:
                res = EpisodeResult.from_json(r)
                label = res.method if order == "-" else f"{res.method} ({order})"
                results.setdefault(k, []).append(dataclasses.replace(res, method=label))
    paths: dict[str, Path] = {}
    rows = []
    for (k, label), u in series.items():
        if k == 1 or k not in ours or label == ours[k]:
            continue
        mean, ci, n = paired_difference(u, series[(k, ours[k])])
        if n:
            rows.append({"K": k, "method": label, "vs": ours[k], "n": n, "diff_mean": mean, "diff_ci95": ci})
    if rows:
        table = pd.DataFrame(rows).sort_values(["K", "diff_mean"], ascending=[True, False], kind="stable")
        paths["pairs_csv"] = atomic_write_text(out / "pairs.csv", table.to_csv(index=False))
        md = ["| K | method | − ours (points, paired 95%) | n |", "|---:|:---|---:|---:|"]
        md += [f"| {r.K} | {r.method} | {100 * r.diff_mean:+.2f} ± {100 * r.diff_ci95:.2f} | {r.n} |"
               for r in table.itertuples()]
        paths["pairs_md"] = atomic_write_text(out / "pairs.md", "\n".join(md) + "\n")
    frames = {k: picks_frame(v) for k, v in results.items() if k > 1}
    frames = {k: f for k, f in frames.items() if not f.empty}
    if frames:
        table = pd.concat([pick_summary(f).assign(K=k) for k, f in sorted(frames.items())], ignore_index=True)
        paths["ordering_csv"] = atomic_write_text(out / "ordering.csv", table.to_csv(index=False, float_format="%.6g"))
        md = ["| K | method | rank | rank early | rank middle | rank late | largest first |",
              "|---:|:---|---:|---:|---:|---:|---:|"]
        md += [f"| {r.K} | {r.method} | {r.rank_norm_mean:.3f} | {r.rank_norm_early:.3f} | {r.rank_norm_middle:.3f} | "
               f"{r.rank_norm_late:.3f} | {100 * r.largest_first:.1f}% |" for r in table.itertuples()]
        paths["ordering_md"] = atomic_write_text(out / "ordering.md", "\n".join(md) + "\n")
        k = max(frames)
        paths["pick_rank"] = plot_pick_ranks(frames[k], out / "pick_rank.png", f" (buffer K = {k})")
    return paths


#: the sweep column of each experiment's pivot table and plot (None: no sweep)
_SWEEP = {"noise": "sigma", "buffered": "K", "unseen": "shapes", "transfer": "weights"}


def _fmt_setting(key: str, v) -> str:
    if key == "sigma":
        return f"{100 * float(v):g}%"
    return str(v)


def _pct(x: float, sign: bool = False) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    return f"{100 * x:+.2f}" if sign else f"{100 * x:.2f}"


_HEAD = {"sigma": ("σ (AABB diagonal)", r"$\sigma$ (AABB diag.)"), "K": ("K", "$K$"), "order": ("Order", "Order"),
         "shapes": ("Shapes", "Shapes"), "weights": ("Weights", "Weights")}


def write_experiment_tables(name: str, rows: list[dict], out: Path) -> dict[str, Path]:
    """Write ``table.csv`` (raw fractions), ``table.md`` and ``table.tex`` (%), and the sweep's plot.

    The Markdown adds, for a sweep (noise, buffered, unseen, transfer), a pivot table of the
    utility per method (rows) and setting (columns).
    """
    import pandas as pd

    from packbench.bench.report import _tex_escape

    out = Path(out)
    if not rows:
        raise ValueError(f"{out}: no cell has a finished sequence yet; nothing to tabulate")
    df = pd.DataFrame(rows)
    setting = [c for c in ("sigma", "K", "order", "shapes", "weights") if c in df.columns]
    paths = {"csv": atomic_write_text(out / "table.csv", df.to_csv(index=False))}

    def cells_of(r, tex: bool) -> list[str]:
        pm = r"$\pm$" if tex else "±"
        ci = "" if math.isnan(r["utility_ci95"]) else f" {pm} {_pct(r['utility_ci95'])}"
        none = "--" if tex else "—"
        diff = none if math.isnan(r["diff_mean"]) else _pct(r["diff_mean"], sign=True) + (
            "" if math.isnan(r["diff_ci95"]) else f" {pm} {_pct(r['diff_ci95'])}")
        ref = r["reference"]
        vals = [_fmt_setting(c, r[c]) for c in setting] + [r["method"], _pct(r["utility_mean"]) + ci, diff, ref,
                                                             str(int(r["n_episodes"])), str(int(r["n_failed"]))]
        return [_tex_escape(v) if tex and i not in (len(setting) + 1, len(setting) + 2) else v
                for i, v in enumerate(vals)]

    md_head = [_HEAD[c][0] for c in setting] + ["Method", "Utility (%)", "Δ vs reference (%, paired 95%)",
                                                 "Reference", "n", "Failed"]
    md = [f"# Experiment {name}", "", "| " + " | ".join(md_head) + " |",
          "|" + "|".join(":---" if i < len(setting) + 1 else "---:" for i in range(len(md_head))) + "|"]
    md += ["| " + " | ".join(v.replace("|", r"\|") for v in cells_of(r, False)) + " |" for r in rows]
    sweep = _SWEEP.get(name)
    if sweep is not None:
        label = (df["method"] + ("" if "order" not in df else df["order"].map(lambda o: "" if o == "-" else f" ({o})")))
        piv = df.assign(series=label, u=df["utility_mean"] * 100)
        cols = list(dict.fromkeys(piv[sweep]))
        md += ["", f"Utility (%) per method and {_HEAD[sweep][0]}:", "",
               "| Method | " + " | ".join(_fmt_setting(sweep, c) for c in cols) + " |",
               "|:---|" + "---:|" * len(cols)]
        for series in dict.fromkeys(piv["series"]):
            g = piv[piv["series"] == series].set_index(sweep)["u"]
            md.append(f"| {series} | " + " | ".join(f"{g[c]:.2f}" if c in g.index else "—" for c in cols) + " |")
    paths["md"] = atomic_write_text(out / "table.md", "\n".join(md) + "\n")
    tex_head = [_HEAD[c][1] for c in setting] + ["Method", r"Uti.\ (\%)", r"$\Delta$ (\%)", "Reference", "$n$",
                                                 "Failed"]
    tex = ["% Generated by packbench.bench.experiments; needs \\usepackage{booktabs}.",
           "% Utility as % of the container volume; Delta: paired difference to the reference, 95% interval.",
           r"\begin{tabular}{" + "l" * (len(setting) + 1) + "rrlrr}", r"\toprule", " & ".join(tex_head) + r" \\",
           r"\midrule", *(" & ".join(cells_of(r, True)) + r" \\" for r in rows), r"\bottomrule", r"\end{tabular}"]
    paths["tex"] = atomic_write_text(out / "table.tex", "\n".join(tex) + "\n")
    if name in ("noise", "buffered"):
        paths["plot"] = _plot_sweep(df, "sigma" if name == "noise" else "K", out)
    return paths


def _plot_sweep(df, x: str, out: Path) -> Path:
    """Utility (%) against the sweep's setting, one line per method (and ordering), 95% intervals as bars."""
    from packbench.bench.report import _colors, _new_figure, _save

    label = df["method"] + ("" if "order" not in df else df["order"].map(lambda o: "" if o == "-" else f" ({o})"))
    df = df.assign(series=label)
    series = list(dict.fromkeys(df["series"]))
    fig = _new_figure(4)
    ax = fig.add_subplot()
    for s, color in zip(series, _colors(len(series))):
        g = df[df["series"] == s].sort_values(x)
        xs = g[x].astype(float) * (100.0 if x == "sigma" else 1.0)
        ax.errorbar(xs, 100 * g["utility_mean"], yerr=100 * g["utility_ci95"].fillna(0.0), marker="o", capsize=3,
                    color=color, label=s)
    ax.set_xlabel("point noise σ (% of the AABB diagonal)" if x == "sigma" else "buffer size K")
    ax.set_ylabel("utility (% of container volume)")
    ax.set_title("Utility against " + ("point noise" if x == "sigma" else "buffer size"))
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return _save(fig, out / f"utility_vs_{'sigma' if x == 'sigma' else 'k'}.png")
