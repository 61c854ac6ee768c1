"""Command-line interface: a thin click group.

Each command builds configs and calls the library; heavy modules are imported inside the
commands so ``packbench --help`` is instant.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import click

from packbench._modes import SIM_MODES  # numpy-free: --help stays fast
from packbench.cli_util import (
    SafeGroup,
    env_sets,
    explicit,
    fail,
    merge_flags,
    one_door,
    parse_sets,
    parse_size,
    refuse_inert_split,
)
from packbench.cli_util import checkpoint_arg as _checkpoint_arg

_POS_INT = click.IntRange(min=1)
_NONNEG_INT = click.IntRange(min=0)
_POS_SECONDS = click.FloatRange(min=0.0, min_open=True)


@click.group(cls=SafeGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="packbench")
def main() -> None:
    """packbench: packing datasets and benchmarks for online 3D packing (Zhao et al., TOG 2023)."""
    from packbench._signals import sigterm_interrupts

    sigterm_interrupts()  # kill / a scheduler's time limit stops a command as Ctrl-C does


# --------------------------------------------------------------------------- prepare
@main.command()
@click.argument("name")
@click.option("--source", "sources", multiple=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Folder of meshes to use instead of the recipe's default source (repeatable).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Dataset folder (default: <data root>/datasets/NAME-vN).")
@click.option("--workers", type=_NONNEG_INT, default=1, show_default=True,
              help="Supervised worker processes (0 = in-process, no crash isolation).")
@click.option("--limit", type=_POS_INT, default=None,
              help="Prepare only the first N shapes (solids for the cut recipes; smoke tests).")
@click.option("--strict", is_flag=True, help="Exit non-zero if any input is rejected.")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override a prepare config field, e.g. --set dedup.c=0.05 (repeatable).")
@click.option("--timeout", type=_POS_SECONDS, default=600.0, show_default=True, help="Per-object time limit, seconds.")
@click.option("--no-cache", is_flag=True, help="Recompute every stage.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
@click.pass_context
def prepare(ctx, name, sources, out, workers, limit, strict, sets, timeout, no_cache, no_progress, as_json):
    """Build the dataset NAME (blockout, general, kitchen, abc, cut, cut16, cut32, jigsaw16) through the full pipeline.

    watertight -> stable poses -> convex parts -> simulator check -> dedup -> points.
    """
    from packbench.build.catalog import get_recipe
    from packbench.build.prepare import PrepareError, prepare_dataset
    from packbench.config import ConfigError
    from packbench.paths import datasets_root
    from packbench.registry import RegistryError

    if workers == 0 and explicit(ctx, "timeout"):
        fail(f"--timeout {timeout:g}: needs --workers >= 1 (an in-process object cannot be stopped)")
    overrides = parse_sets(sets)
    coacd_limit = (overrides.get("decompose") or {}).get("timeout_s") if isinstance(overrides.get("decompose"),
                                                                                      dict) else None
    if workers >= 1 and coacd_limit is not None:
        fail(f"--set decompose.timeout_s={coacd_limit}: CoACD's own time limit, used with --workers 0 (where it "
             f"runs in a child process); with worker processes --timeout limits each object")
    try:
        recipe = get_recipe(name)
        cfg = recipe.prepare_config(overrides)
        shapes, source_desc = recipe.shapes(list(sources), limit, cfg.seed, cfg)
    except (RegistryError, ConfigError, ValueError) as exc:
        fail(str(exc))
    out = out or datasets_root() / recipe.id
    try:
        report = prepare_dataset(
            shapes, out, cfg, name=recipe.name, sources=source_desc, env_hints=recipe.env_hints,
            sequence_generator=recipe.sequence_generator, workers=workers, timeout_s=timeout, strict=strict,
            progress=not no_progress and not as_json,
            use_cache=not no_cache,
        )
    except PrepareError as exc:
        fail(str(exc))
    instances = None
    if recipe.finish is not None:
        from packbench.build.certificate import CertificateError

        try:
            instances = recipe.finish(report.path, cfg, None if as_json else lambda m: click.echo(f"  {m}", err=True))
        except CertificateError as exc:
            fail(str(exc))
    summary = {
        "dataset": recipe.id, "path": str(report.path), "n_shapes": report.n_shapes,
        "n_raw_poses": report.n_raw_poses, "n_verified_poses": report.n_verified_poses,
        "n_poses": report.n_poses, "n_rejected": len(report.rejected), "n_reused": report.n_reused,
        "seconds": round(report.seconds, 3), "stage_seconds": {k: round(v, 3) for k, v in report.stage_seconds.items()},
    }
    if instances is not None:
        summary.update(n_instances=instances.n_emitted, n_instances_dropped=len(instances.dropped))
    if as_json:
        click.echo(json.dumps(summary))
        return
    click.echo(f"prepared {recipe.id} -> {report.path}")
    click.echo(f"  shapes          {report.n_shapes}  (reused from a previous run: {report.n_reused})")
    click.echo(f"  raw poses       {report.n_raw_poses}")
    click.echo(f"  verified poses  {report.n_verified_poses}")
    click.echo(f"  kept poses      {report.n_poses}")
    click.echo(f"  rejected        {len(report.rejected)}")
    for r in report.rejected[:20]:
        click.echo(f"    - {r['name']}: {r['reason']}")
    if instances is not None:
        click.echo(f"  instances       {instances.n_emitted} with a certificate that survived physics "
                   f"(dropped {len(instances.dropped)} of {instances.n_cut})")
    click.echo(f"  time            {report.seconds:.1f} s  " + ", ".join(
        f"{k} {v:.1f}s" for k, v in summary["stage_seconds"].items()))


# --------------------------------------------------------------------------- datasets
@main.group()
def datasets() -> None:
    """Inspect prepared datasets."""


@datasets.command("info")
@click.argument("name_or_path")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def datasets_info(name_or_path, as_json):
    """Summary of a prepared dataset (by name under the data root, or by folder)."""
    from packbench.datasets.store import DatasetError, load_dataset

    try:
        ds = load_dataset(name_or_path)
    except DatasetError as exc:
        fail(str(exc))
    s = ds.summary()
    if as_json:
        click.echo(json.dumps(s))
        return
    for key in ("name", "path", "schema_version", "packbench_version", "created", "container_m", "config_hash",
                "content_hash", "env_hints", "sequence_generator", "software", "n_shapes", "n_raw_poses",
                "n_verified_poses", "n_poses", "n_rejected", "categories"):
        click.echo(f"{key:18s} {s[key]}")
    click.echo(f"{'sources':18s} " + "; ".join(json.dumps(x) for x in s["sources"]))
    click.echo("")
    click.echo(f"{'object':24s} {'category':10s} {'volume cm3':>10s} {'extents cm':>20s} {'hulls':>5s} {'poses':>5s}")
    for o in ds.objects:
        ext = "x".join(f"{e * 100:.1f}" for e in o.extents)
        click.echo(f"{o.name[:24]:24s} {str(o.category or '-'):10s} {o.volume * 1e6:10.1f} {ext:>20s} "
                   f"{o.n_hulls:5d} {len(o.poses):5d}")
    for r in ds.manifest.get("rejected", []):
        click.echo(f"rejected: {r['name']}: {r['reason']}")


@datasets.command("verify")
@click.argument("name_or_path")
def datasets_verify(name_or_path):
    """Check a whole prepared build; one line per problem, exit 0 when clean, 2 otherwise.

    File digests, every mesh/parts/points file parses with sane shapes and finite values, poses
    are rigid, volumes match the meshes.
    """
    from packbench.datasets.verify import verify_dataset

    root, problems, n = verify_dataset(name_or_path)
    for line in problems:
        click.echo(line)
    if problems:
        fail(f"{root}: {len(problems)} problem(s) found in {n} object(s)")
    click.echo(f"ok: {root}: {n} object(s), every check passed")


@datasets.command("list")
def datasets_list():
    """Built-in recipes and the datasets prepared under the data root."""
    from packbench.paths import datasets_root
    from packbench.registry import datasets as registry

    click.echo("recipes:")
    for spec in registry:
        click.echo(f"  {spec.id:14s} {spec.description}")
    root = datasets_root()
    found = sorted(p for p in root.glob("*") if (p / "manifest.json").exists()) if root.exists() else []
    click.echo(f"prepared under {root}:")
    for p in found:
        click.echo(f"  {p.name}")
    if not found:
        click.echo("  (none)")


# --------------------------------------------------------------------------- sequences
@main.command()
@click.argument("name_or_path")
@click.option("-n", "--n", "n", type=_POS_INT, default=2000, show_default=True,
              help="Number of sequences (-n as in eval).")
@click.option("--seed", type=int, default=0, show_default=True, help="Master seed.")
@click.option("--split", type=click.Choice(["test", "train", "validation"]), default="test", show_default=True)
@click.option("--generator", default=None,
              help="uniform or category (default: the dataset's, recorded by its recipe: category for Kitchen).")
@click.option("--shapes", type=click.Choice(["all", "seen", "unseen"]), default="all", show_default=True,
              help="Draw from all shapes, or from the seen / unseen (held-out) shapes of the seeded split.")
@click.option("--shape-fraction", type=click.FloatRange(0.0, 1.0, min_open=True, max_open=True), default=None,
              help="Share of the shapes held out (per category for a category-emitter dataset) [default: 0.2].")
@click.option("--shape-seed", type=_NONNEG_INT, default=None, help="Seed of the shape split [default: 0].")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="JSON-lines file.")
def sequences(name_or_path, n, seed, split, generator, shapes, shape_fraction, shape_seed, out):
    """Generate N online sequences of a prepared dataset and write them with their SHA-256.

    The header records the dataset build, the generator, the seed, the split and the shape
    subset (with the held-out shapes' names when it is not ``all``).
    """
    from packbench.config import ConfigError, ShapeSplitConfig
    from packbench.datasets.sequences import generate_sequences, sequence_header, write_sequences
    from packbench.datasets.store import DatasetError, load_dataset
    from packbench.env.factory import make_generator

    if shapes == "all" and (shape_fraction is not None or shape_seed is not None):
        fail("--shape-fraction/--shape-seed: they set the held-out split, used only with --shapes seen or unseen")
    try:
        split_cfg = ShapeSplitConfig(subset=shapes, fraction=0.2 if shape_fraction is None else shape_fraction,
                                     seed=0 if shape_seed is None else shape_seed)
        ds = load_dataset(name_or_path)
        gen, gen_id = make_generator(ds, generator, shapes=split_cfg)
    except (DatasetError, ConfigError, ValueError, KeyError) as exc:
        fail(str(exc))
    seqs = generate_sequences(gen, n, seed, split)
    sha = write_sequences(out, seqs, sequence_header(ds, gen_id, seed, split, shapes=split_cfg))
    mean_len = sum(len(s) for s in seqs) / max(1, len(seqs))
    which = "" if shapes == "all" else f" of the {shapes} shapes"
    click.echo(f"wrote {len(seqs)} {split} sequences{which} ({mean_len:.1f} items each) to {out}  sha256 {sha}")


# --------------------------------------------------------------------------- eval
@main.command("eval")
@click.option("--dataset", default="blockout", show_default=True, help="Prepared dataset name or folder.")
@click.option("--method", "methods", multiple=True, required=True,
              help="Method id (repeatable): random, random-candidate, ff, mtpe, hm, blbf, *-candidates, ours, "
                   "lfss-ours, pis-blbf.")
@click.option("--order", type=click.Choice(["lfss", "random", "joint"]), default=None,
              help="Buffer ordering for heuristics when --buffer > 1 (default: joint scoring); refused by methods "
                   "that pick the object themselves (ours, lfss-ours, pis-blbf).")
@click.option("--buffer", type=_POS_INT, default=None,
              help="Buffer size K (default 1 = strictly online); the same as --set env.buffer_size=K.")
@click.option("-n", "n", type=_POS_INT, default=None,
              help="Number of test sequences (default 2000; on a known-optimum dataset such as cut, all of its "
                   "instances).")
@click.option("--sequences", type=click.Path(exists=True, dir_okay=False), default=None,
              help="JSON-lines test set (from `packbench sequences`) instead of generating one.")
@click.option("--seed", type=int, default=0, show_default=True, help="Master seed of the test set.")
@click.option("--workers", type=_NONNEG_INT, default=2, show_default=True, help="Worker processes (0 = in-process).")
@click.option("--backend", type=click.Choice(["local", "ray"]), default="local", show_default=True)
@click.option("--ray-address", default=None, help="Ray cluster address (default: a local Ray instance).")
@click.option("--checkpoint", callback=_checkpoint_arg, default=None, metavar="PATH",
              help="Checkpoint for `ours`: its stem, .pt or .json (default: the shipped weights for the dataset).")
@click.option("--weights", default=None, metavar="DATASET",
              help="Transfer: the learned methods use the shipped weights of DATASET (e.g. general) instead of the "
                   "evaluated dataset's; recorded in run.json, and Δθ/N/P follow the weights where they differ "
                   "(said in the output). Exclusive with --checkpoint.")
@click.option("--shapes", type=click.Choice(["all", "seen", "unseen"]), default=None,
              help="Test on all shapes, or the seen / unseen ones of the seeded split (default all); the same as "
                   "--set env.shapes.subset=...; fraction and seed: --set env.shapes.fraction=0.2 / .seed=0.")
@click.option("--sim-mode", type=click.Choice(SIM_MODES), default=None,
              help="Physics mode (default full, the test protocol); the same as --set env.sim.mode=MODE.")
@click.option("--episode-timeout", type=_POS_SECONDS, default=600.0, show_default=True, help="Seconds per episode.")
@click.option("--retries", type=_NONNEG_INT, default=2, show_default=True,
              help="Times an episode whose worker crashed or timed out is played again.")
@click.option("--set", "sets", multiple=True, metavar="env.KEY=VALUE",
              help="Override an environment setting, e.g. --set env.dg=1 (repeatable).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Run folder (default: <data root>/runs/<dataset>-<hash>). Re-running into it resumes.")
@click.option("--no-progress", is_flag=True)
@click.pass_context
def eval_cmd(ctx, dataset, methods, order, buffer, n, sequences, seed, workers, backend, ray_address, checkpoint,
             weights, shapes, sim_mode, episode_timeout, retries, sets, out, no_progress):
    """Benchmark methods on the same test sequences and write the paper's tables.

    Exit status: 0 when every episode has a result; 2 for bad input; 3 when some episodes
    still have none after their retries (the tables then cover the sequences every method
    finished, failures.jsonl lists the rest, and re-running the command retries them).
    """
    from packbench.bench.report import format_table
    from packbench.bench.runner import EvalConfig, IncompleteRunError, evaluate, run_hash
    from packbench.config import ConfigError
    from packbench.datasets.sequences import SequenceFileError
    from packbench.datasets.store import DatasetError
    from packbench.paths import data_root
    from packbench.registry import RegistryError

    env = env_sets(sets)
    one_door(env, "sim.mode", sim_mode, "--sim-mode", prefix="env.")
    one_door(env, "shapes.subset", shapes, "--shapes", prefix="env.")
    buffer = one_door(env, "buffer_size", buffer, "--buffer", pop=True, prefix="env.")
    buffer = 1 if buffer is None else buffer  # 0 or a negative K is refused by EvalConfig, not replaced
    refuse_inert_split(env)
    _refuse_unused_eval_options(ctx, buffer)
    try:
        cfg = EvalConfig(dataset=dataset, methods=tuple(methods), order=order, buffer=buffer, n=n, seed=seed,
                         sequences=sequences, workers=workers, backend=backend, ray_address=ray_address,
                         episode_timeout_s=episode_timeout, env=env, checkpoint=checkpoint, weights=weights,
                         retries=retries)
    except ConfigError as exc:
        fail(str(exc))
    out = out or data_root() / "runs" / f"{Path(dataset).name}-{run_hash(cfg)[:8]}"
    try:
        _, summary = evaluate(cfg, out, progress=not no_progress)
    except IncompleteRunError as exc:
        if exc.summary is not None:
            click.echo(format_table(exc.summary))
        fail(str(exc), code=3)
    except (DatasetError, RegistryError, ConfigError, SequenceFileError, ValueError, ImportError) as exc:
        fail(str(exc))
    click.echo(format_table(summary))
    click.echo(f"results in {out}")


def _refuse_unused_eval_options(ctx, buffer: int) -> None:
    """Refuse eval options that the other options leave without effect (none is ignored silently)."""
    p = ctx.params
    if p["ray_address"] is not None and p["backend"] != "ray":
        fail(f"--ray-address {p['ray_address']}: only used with --backend ray (the local backend starts its "
             f"own worker processes)")
    if p["backend"] == "ray" and explicit(ctx, "workers"):
        fail("--workers: not used with --backend ray (Ray schedules the episodes on its cluster's CPUs)")
    if p["sequences"] is not None and explicit(ctx, "n"):
        fail(f"-n {p['n']}: not used with --sequences (the file sets the test set and its size); give one")
    if p["checkpoint"] is not None and p["weights"] is not None:
        fail(f"--checkpoint {p['checkpoint']} and --weights {p['weights']}: give one (a checkpoint file, or the "
             f"shipped weights of dataset {p['weights']})")
    if p["sequences"] is not None and p["shapes"] not in (None, "all"):
        fail(f"--shapes {p['shapes']}: not used with --sequences (the file sets the test set; make one of the "
             f"{p['shapes']} shapes with `packbench sequences --shapes {p['shapes']}`); give one")
    if p["order"] is not None and buffer == 1:
        fail(f"--order {p['order']}: a buffer ordering needs --buffer K > 1 (with one object there is "
             f"nothing to order)")


# --------------------------------------------------------------------------- experiment
#: experiment options besides -n, --seed, --workers, --sim-mode, --out: (parameter, flag)
_EXPERIMENT_FLAGS = (("methods", "--method"), ("checkpoint", "--checkpoint"), ("weights", "--weights"),
                     ("shape_fraction", "--shape-fraction"), ("shape_seed", "--shape-seed"), ("control", "--control"))


@main.command()
@click.argument("name", type=click.Choice(["online", "buffered", "noise", "unseen", "transfer", "ablation"]))
@click.option("--dataset", default="blockout", show_default=True, help="Prepared dataset name or folder.")
@click.option("-n", "n", type=_POS_INT, default=2000, show_default=True, help="Test sequences per cell (the protocol).")
@click.option("--seed", type=int, default=0, show_default=True, help="Master seed of the test set.")
@click.option("--workers", type=_NONNEG_INT, default=2, show_default=True, help="Worker processes (0 = in-process).")
@click.option("--method", "methods", multiple=True,
              help="Method id (repeatable), replacing the experiment's default list (transfer: the reference "
                   "heuristics; ablation default: ours, ours-complete, ours-inline, ours-orientation, "
                   "ours-heuristics).")
@click.option("--sim-mode", type=click.Choice(SIM_MODES), default=None,
              help="Physics of every cell (default full, the test protocol).")
@click.option("--checkpoint", callback=_checkpoint_arg, default=None, metavar="PATH",
              help="Weights of the learned methods (unseen: required, the policy trained on the seen shapes; "
                   "transfer: one more cell, `ours` with this checkpoint, the environment adapted to it).")
@click.option("--weights", "weights", multiple=True, metavar="DATASET",
              help="transfer: the datasets whose shipped weights `ours` uses (repeatable; default: every one shipped).")
@click.option("--shape-fraction", type=click.FloatRange(0.0, 1.0, min_open=True, max_open=True), default=None,
              help="unseen: share of the shapes held out, as in training [default: 0.2].")
@click.option("--shape-seed", type=_NONNEG_INT, default=None, help="unseen: seed of the shape split [default: 0].")
@click.option("--control", callback=_checkpoint_arg, default=None, metavar="PATH",
              help="unseen: a checkpoint trained on all shapes (e.g. packbench/learned/weights/<dataset>), one more "
                   "cell on the unseen shapes; its Δ to the held-out policy is what holding the shapes out cost.")
@click.option("--episode-timeout", type=_POS_SECONDS, default=600.0, show_default=True, help="Seconds per episode.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Experiment folder (default: <data root>/runs/experiments/NAME-<dataset>-<hash>). Re-running "
                   "into it resumes.")
@click.option("--no-progress", is_flag=True)
@click.pass_context
def experiment(ctx, name, dataset, n, seed, workers, methods, sim_mode, checkpoint, weights, shape_fraction,
               shape_seed, control, episode_timeout, out, no_progress):
    """Run one of the method's experiments: eval cells in one folder, one combined table.

    \b
    online    heuristics, surface-candidates and ours; paired Δ to the best heuristic
    buffered  K = 1, 3, 5, 10: ours, pis-blbf, lfss-ours; heuristics with --order lfss / joint
    noise     point noise σ = 0, 1, 3, 5, 10% of the AABB diagonal (env.noise_sigma)
    unseen    --checkpoint (trained on the seen shapes) on unseen shapes and on all (--control: all-shapes weights too)
    transfer  ours with each dataset's shipped weights (eval --weights W) and --checkpoint vs the heuristics
    ablation  the action-space variants of ours, each in its own env.action_space; Δ to ours

    Writes table.csv/.md/.tex (and utility_vs_sigma.png / utility_vs_k.png) into the folder.
    Exit status: 0 done; 2 bad input; 3 some episodes still have no result (re-run to retry).
    """  # noqa: D301 (click's \b keeps the list's lines; a raw docstring would not)
    from packbench.bench.experiments import OPTIONS_USED, ExperimentConfig, ExperimentIncomplete, run_experiment
    from packbench.config import ConfigError
    from packbench.datasets.sequences import SequenceFileError
    from packbench.datasets.store import DatasetError
    from packbench.registry import RegistryError

    for param, flag in _EXPERIMENT_FLAGS:
        if explicit(ctx, param) and param not in OPTIONS_USED[name]:
            uses = ", ".join(f for p, f in _EXPERIMENT_FLAGS if p in OPTIONS_USED[name])
            fail(f"{flag}: not used by the {name} experiment (besides -n, --seed, --workers, --sim-mode and --out it "
                 f"takes {uses})")
    try:
        cfg = ExperimentConfig(name=name, dataset=dataset, n=n, seed=seed, workers=workers,
                               methods=tuple(methods) or None, sim_mode=sim_mode, checkpoint=checkpoint,
                               weights=tuple(weights) or None, shape_fraction=shape_fraction, shape_seed=shape_seed,
                               control=control, episode_timeout_s=episode_timeout)
        result = run_experiment(cfg, out, progress=not no_progress)
    except ExperimentIncomplete as exc:
        fail(str(exc), code=3)
    except (DatasetError, RegistryError, ConfigError, SequenceFileError, ValueError, ImportError) as exc:
        fail(str(exc))
    click.echo(result["paths"]["md"].read_text())
    for p in result["paths"].values():
        click.echo(f"wrote {p}")


# --------------------------------------------------------------------------- train
@main.command()
@click.option("--dataset", default="blockout", show_default=True, help="Prepared dataset name or folder.")
@click.option("--hours", type=_POS_SECONDS, default=None, help="Wall-clock budget (total over resumes).")
@click.option("--steps", type=_POS_INT, default=None, help="Environment-step budget (total over resumes).")
@click.option("--workers", type=_NONNEG_INT, default=2, show_default=True,
              help="Simulation workers stepped by the actor (0 = synchronous, single process).")
@click.option("--backend", type=click.Choice(["local", "ray"]), default="local", show_default=True)
@click.option("--sim-mode", type=click.Choice(SIM_MODES), default=None,
              help="Training physics (default partial; validation uses eval_sim_mode, default full); the same as "
                   "--set env.sim.mode=MODE.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Run folder (default: <data root>/runs/<dataset>).")
@click.option("--resume", is_flag=True, help="Continue the run in --out after an interruption.")
@click.option("--init-from", callback=_checkpoint_arg, default=None, metavar="PATH",
              help="Start from this checkpoint's weights (its stem, .pt or .json).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override a TrainConfig field, e.g. --set lr=5e-5 --set teacher=blbf-candidates.")
@click.option("--export", "export_to", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="After training, copy the best checkpoint to DIR/<dataset>.{pt,json} "
                   "(DIR/<dataset>-<space> when trained with --set env.action_space=SPACE).")
@click.pass_context
def train(ctx, dataset, hours, steps, workers, backend, sim_mode, out, resume, init_from, seed, sets, export_to):
    """Train the candidate-Q placement policy with asynchronous Rainbow (docs/method/policies.md)."""
    from packbench.config import ConfigError
    from packbench.learned.train import TrainConfig, export_policy
    from packbench.learned.train import train as run_training

    flags = {"dataset": "dataset", "hours": "hours", "steps": "steps", "workers": "workers", "backend": "backend",
             "resume": "resume", "init_from": "init_from", "seed": "seed"}
    overrides = parse_sets(sets)
    if "sim_mode" in overrides:
        fail(f"--set sim_mode={overrides['sim_mode']}: the training physics is spelt env.sim.mode, as in eval and "
             f"tune (--set env.sim.mode=MODE or --sim-mode MODE)")
    if sim_mode is not None:
        one_door(overrides, "env.sim.mode", sim_mode, "--sim-mode")
    try:
        if resume:
            # the run's own config, with what this command line gives (changes of a key a resume
            # must keep are refused); defaults of the flags do not stand in for the recorded values
            from click.core import ParameterSource

            from packbench.learned.train import default_run_dir, load_run_config

            typed = (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT)
            explicit = {name: key for name, key in flags.items()
                        if name != "resume" and ctx.get_parameter_source(name) in typed}
            given = merge_flags(ctx, overrides, explicit)
            out = out if out is not None else default_run_dir(given.get("dataset", dataset))
            cfg = load_run_config(out, **given)
        else:
            if isinstance(overrides.get("env"), dict):
                refuse_inert_split(overrides["env"])
            cfg = TrainConfig.from_dict(merge_flags(ctx, overrides, flags))
            _refuse_inert_train_settings(overrides, cfg)
        summary = run_training(cfg, out)
    except (ConfigError, ValueError, ImportError, FileNotFoundError) as exc:
        fail(str(exc))
    click.echo(json.dumps(summary, indent=2, default=str))
    if export_to is not None:
        pt, js = export_policy(summary.get("out_dir", out), export_to, log=click.echo)
        click.echo(f"exported {pt} and {js}")


def _refuse_inert_train_settings(overrides: dict, cfg) -> None:
    """Refuse a ``--set`` of train that the run's other settings leave without effect."""
    from packbench.config import flatten

    given = flatten(overrides)
    for key, why in cfg.inert_settings().items():
        if key in given and not (key == "backend" and given[key] == "local"):  # local: the flag's default
            door = "--backend " if key == "backend" else f"--set {key}="
            fail(f"{door}{given[key]}: not used by this run: {why}")


# --------------------------------------------------------------------------- tune
@main.command()
@click.option("--dataset", default="blockout", show_default=True, help="Prepared dataset name or folder.")
@click.option("--population", type=_POS_INT, default=20, show_default=True, help="Weight vectors per iteration.")
@click.option("--iterations", type=_POS_INT, default=10, show_default=True, help="Cross-entropy iterations.")
@click.option("--episodes", type=_POS_INT, default=12, show_default=True,
              help="Training sequences each weight vector plays per iteration.")
@click.option("--sim-mode", type=click.Choice(SIM_MODES), default=None,
              help="Physics of the tuning episodes (default kinematic, where it matches full physics, as on BlockOut); "
                   "the same as --set env.sim.mode=MODE.")
@click.option("--workers", type=_NONNEG_INT, default=2, show_default=True, help="Worker processes (0 = in-process).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--set", "sets", multiple=True, metavar="env.KEY=VALUE",
              help="Override an environment setting, e.g. --set env.dg=1 (repeatable).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Weights file (default: <data root>/tuned/surface-<dataset>.json, which eval then uses).")
@click.pass_context
def tune(ctx, dataset, population, iterations, episodes, sim_mode, workers, seed, sets, out):
    """Tune the surface evaluation (`surface-candidates`) for a dataset by the cross-entropy method.

    Uses the dataset's training sequences only. Resumes an interrupted run.
    """
    from packbench.bench.tune import TuneConfig, tune_surface
    from packbench.config import ConfigError
    from packbench.datasets.store import DatasetError

    env = env_sets(sets)
    refuse_inert_split(env)
    if sim_mode is not None:
        one_door(env, "sim.mode", sim_mode, "--sim-mode", prefix="env.")
    try:
        cfg = TuneConfig(dataset=dataset, population=population, iterations=iterations, episodes=episodes,
                         workers=workers, seed=seed, env=env)
        result = tune_surface(cfg, out)
    except (ConfigError, DatasetError, ValueError) as exc:
        fail(str(exc))
    hist = result["meta"]["history"]
    weights = dict(zip(result["features"], (round(w, 4) for w in result["weights"])))
    click.echo(f"wrote {result['path']}: weights {weights}, "
               f"reach {result['reach']} cells; last iteration's mean member {hist[-1]['mean_member']:.4f}")


# --------------------------------------------------------------------------- report / render
@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--against", "against", multiple=True, metavar="METHOD",
              help="Also pair every method's utility against METHOD (repeatable; the best method is "
                   "always a reference). A method id with or without its -vN suffix.")
def report(run_dir, against):
    """Tables and PNG plots (utility distribution, utility vs objects, decision time) of a run.

    With two or more methods it also writes paired.md / paired.csv: every method minus the best
    one (and minus each --against METHOD), paired by sequence, with 95% intervals.
    """
    import pandas as pd

    from packbench.bench.metrics import MetricsError, complete_sequences
    from packbench.bench.report import format_table, write_paired, write_report

    path, records = run_dir / "episodes.csv", run_dir / "episodes.jsonl"
    # a run still going or interrupted (also one adding methods to a finished folder, whose
    # records then hold episodes its table lacks): the sequences every method has finished so far
    partial = records.exists() and (not path.exists() or _records_beyond_table(records, path))
    if partial:
        path = run_dir / "episodes.jsonl"
        df = _episodes_so_far(path)
    elif not path.exists():
        fail(f"{path}: no episode table; run packbench eval first")
    else:
        try:
            df = pd.read_csv(path)
        except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError) as exc:
            fail(f"{path}: not an episode table ({type(exc).__name__}: {str(exc).splitlines()[0]})")
    try:
        complete, missing = complete_sequences(df) if {"method", "sequence_id"} <= set(df.columns) else (df, {})
        if partial:  # sequences not played yet are not failures
            missing = {m: 0 for m in missing}
        summary, paths = write_report(complete, run_dir, failed=missing)
        paired = ""
        if complete["method"].nunique() > 1:
            refs = [str(summary["method"].iloc[0])] + [_tabled_method(m, complete) for m in against]
            paired, more = write_paired(complete, run_dir, refs)
            paths.update(more)
        elif against:
            fail(f"{run_dir}: --against needs two or more methods in the table")
    except MetricsError as exc:
        fail(f"{path}: {exc}")
    paths.update(_pick_report(run_dir, set(complete["method"].astype(str)), set(complete["sequence_id"])))
    if partial:
        click.echo(f"{run_dir}: no final table yet; this one covers the {complete['sequence_id'].nunique()} "
                   f"sequence(s) every method has finished ({len(df)} episodes recorded)")
    click.echo(format_table(summary))
    if paired:
        click.echo("\n" + paired)
    if any(missing.values()):
        click.echo(f"{sum(missing.values())} episode(s) without a result are left out (the 'failed' column); "
                   f"see {run_dir / 'failures.jsonl'}")
    for p in paths.values():
        click.echo(f"wrote {p}")


def _tabled_method(name: str, df) -> str:
    """The episode table's method id for ``name`` (``hm`` or ``hm-v0``); refused when absent."""
    methods = list(dict.fromkeys(df["method"].astype(str)))
    hits = [m for m in methods if m == name] or [m for m in methods if re.fullmatch(re.escape(name) + r"-v\d+", m)]
    if len(hits) != 1:
        fail(f"--against {name}: not one method of the table ({', '.join(methods)})")
    return hits[0]


def _pick_report(run_dir: Path, methods: set[str], sequences: set) -> dict:
    """With a buffer: which object each method packs (packbench.bench.picks), on the tabled episodes."""
    import json

    from packbench.bench.picks import write_pick_report

    path = run_dir / "episodes.jsonl"
    if not path.exists():
        return {}
    results = [r for r in _episode_results(path) if r.method in methods and r.sequence_id in sequences]
    k = None
    try:
        k = json.loads((run_dir / "setup.json").read_text())["setup"]["env_config"]["buffer_size"]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return write_pick_report(results, run_dir, f" (buffer K = {k})" if k else "")


def _records_beyond_table(records: Path, table: Path) -> bool:
    """Whether ``episodes.jsonl`` holds a (method, sequence) result that ``episodes.csv`` lacks."""
    import pandas as pd

    from packbench.bench.runner import load_episode_records

    try:
        got = set(pd.read_csv(table, usecols=["method", "sequence_id"]).itertuples(index=False, name=None))
        recs = load_episode_records(records)
    except (pd.errors.EmptyDataError, pd.errors.ParserError, ValueError, UnicodeDecodeError):
        return False  # the table is read (and its fault reported) below
    if not got:
        return False  # an empty table is reported as such below
    return any((r.get("method"), r.get("sequence_id")) not in got for r in recs if "error" not in r)


def _episode_results(path: Path) -> list:
    """The results in a run folder's ``episodes.jsonl`` (failure records left out); a bad one is one line."""
    from packbench.bench.runner import load_episode_records
    from packbench.types import EpisodeResult

    try:
        return [EpisodeResult.from_json(r) for r in load_episode_records(path) if "error" not in r]
    except (ValueError, KeyError, TypeError) as exc:  # a damaged line names itself
        fail(str(exc) if str(exc).startswith(str(path)) else f"{path}: not an episode record "
             f"({type(exc).__name__}: {exc})")


def _episodes_so_far(path: Path):
    """The per-episode table of a run folder's episode records so far (failure records left out)."""
    from packbench.bench.metrics import episodes_to_frame

    results = _episode_results(path)
    if not results:
        fail(f"{path}: no episode has finished yet")
    return episodes_to_frame(results)


@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--episode", "episode", type=int, default=0, show_default=True, help="Sequence id to render.")
@click.option("--method", default=None, help="Method id (default: the first in the run).")
@click.option("--size", default="480x360", show_default=True, callback=parse_size, help="Image size WxH.")
def render(run_dir, episode, method, size):
    """PNG of the final packing and an animated GIF of the placement sequence (headless).

    On a known-optimum dataset's instances, also a PNG of the packing beside the certificate's.
    """
    from packbench.bench.render import render_beside_certificate, render_episode

    try:
        png, gif = render_episode(run_dir, episode, method, size)
        beside = render_beside_certificate(run_dir, episode, method, size)
    except (ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    click.echo(f"wrote {png}\nwrote {gif}")
    if beside is not None:
        click.echo(f"wrote {beside} (the packing beside the known optimum's certificate)")


if __name__ == "__main__":  # pragma: no cover
    main()
