"""The parameter tables of the documentation, generated from the config dataclasses.

Every configurable field of packbench lives in a frozen dataclass (``packbench/config.py``,
``TrainConfig``, ``NetConfig``, ``RainbowConfig``, ``TuneConfig``, ``EvalConfig``). The pages under
``docs/`` hold generated blocks between markers::

    <!-- params env dg dz dtheta n_candidates -->
    ... table generated from EnvConfig's fields dg, dz, dtheta, n_candidates ...
    <!-- /params -->

(no field list: every field of the group). ``docs/parameters.md`` is generated whole: one row per
parameter with its default and the page that explains it. Defaults come from the dataclasses,
meanings from their docstrings' ``Attributes:`` sections, units from :data:`UNITS` below.

Usage (from the repository root)::

    python docs/params.py            # print every table
    python docs/params.py --write    # regenerate the blocks in docs/*.md and docs/parameters.md
    python docs/params.py --check    # exit 1, naming each out-of-date block (tests/test_docs.py)
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import sys
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))


@dataclass(frozen=True)
class Group:
    """One config dataclass as a user sets it.

    Attributes:
        cls: the dataclass.
        prefix: how a ``--set`` path to its fields starts (``env.sim.``); None when the fields
            are set by command-line flags only.
        how: one sentence saying where the fields are set.
        flags: field -> command-line flag that sets it.
        python_only: fields with neither a flag nor a ``--set`` path.
    """

    cls: type
    prefix: str | None
    how: str
    flags: dict[str, str] = dataclasses.field(default_factory=dict)
    python_only: tuple[str, ...] = ()


def groups() -> dict[str, Group]:
    """Every documented config group, by block id."""
    from packbench import config as c
    from packbench.bench.runner import EvalConfig
    from packbench.bench.tune import TuneConfig
    from packbench.learned.networks import NetConfig
    from packbench.learned.ordering import OrderNetConfig
    from packbench.learned.rainbow import RainbowConfig
    from packbench.learned.train import TrainConfig

    prep = "Set with `packbench prepare NAME --set {path}=VALUE` or in a recipe under `prepare:`."
    out = {
        "prepare": Group(c.PrepareConfig, "", prep.format(path="KEY")),
        "env": Group(c.EnvConfig, "env.",
                     "Set with `--set env.KEY=VALUE` in `packbench eval`, `tune` and `train`, in a recipe under "
                     "`env:` (a hint stored in the dataset), or as a keyword of `gym.make`.",
                     flags={"buffer_size": "eval --buffer"}),
        "env.sim": Group(c.SimConfig, "env.sim.",
                         "Set with `--set env.sim.KEY=VALUE` in `packbench eval`, `tune` and `train`.",
                         flags={"mode": "eval/tune/train --sim-mode"}),
        "env.shapes": Group(c.ShapeSplitConfig, "env.shapes.",
                            "Set with `--set env.shapes.KEY=VALUE` in `packbench eval`, `tune` and `train`; "
                            "`packbench sequences` takes `--shapes`, `--shape-fraction`, `--shape-seed`.",
                            flags={"subset": "eval/sequences --shapes"}),
        "train": Group(TrainConfig, "",
                       "Set with `packbench train --set KEY=VALUE`, or by the flag named in brackets.",
                       flags={"dataset": "--dataset", "hours": "--hours", "steps": "--steps",
                              "workers": "--workers", "backend": "--backend",
                              "resume": "--resume", "init_from": "--init-from", "seed": "--seed"}),
        "train.net": Group(NetConfig, "net.", "Set with `packbench train --set net.KEY=VALUE`."),
        "train.order_net": Group(OrderNetConfig, "order_net.",
                                 "Set with `packbench train --set order_net.KEY=VALUE` (a run with a buffer, "
                                 "`env.buffer_size` > 1)."),
        "train.rainbow": Group(RainbowConfig, "rainbow.",
                               "Set with `packbench train --set rainbow.KEY=VALUE`; the four rows spelt without "
                               "`rainbow.` are TrainConfig fields, which `train` passes to the learner."),
        "tune": Group(TuneConfig, None, "Set by the flags of `packbench tune`, or `TuneConfig(...)` in Python.",
                      flags={"dataset": "--dataset", "population": "--population", "iterations": "--iterations",
                             "episodes": "--episodes", "seed": "--seed",
                             "workers": "--workers", "env": "--set env.KEY=VALUE"},
                      python_only=("elite", "noise", "init_std")),
        "eval": Group(EvalConfig, None, "Set by the flags of `packbench eval`, or `EvalConfig(...)` in Python.",
                      flags={"dataset": "--dataset", "methods": "--method", "order": "--order", "buffer": "--buffer",
                             "n": "-n", "seed": "--seed", "sequences": "--sequences", "workers": "--workers",
                             "backend": "--backend", "ray_address": "--ray-address",
                             "episode_timeout_s": "--episode-timeout", "env": "--set env.KEY=VALUE",
                             "checkpoint": "--checkpoint", "weights": "--weights", "retries": "--retries"},
                      python_only=("generator",)),
    }
    for name in ("stable", "verify", "dedup", "decompose", "watertight", "blockout", "cut", "scale", "source"):
        cls = typing.get_type_hints(c.PrepareConfig)[name]
        out[f"prepare.{name}"] = Group(cls, f"{name}.", prep.format(path=f"{name}.KEY"))
    return out


#: RainbowConfig fields that ``packbench train`` sets from TrainConfig fields of the same name.
RAINBOW_FROM_TRAIN = ("lr", "batch_size", "n_step", "target_update")

#: Units (or allowed values) of fields whose name, type or range metadata does not say it.
#: Suffix rules cover the rest: ``_m`` metres, ``_s`` seconds, ``_rad`` radians, ``_kg_m3``,
#: ``_mb``; booleans, Literal types and fields declared with ``choices`` list their values.
UNITS: dict[str, str] = {
    "*.seed": "integer",
    "*.dataset": "name or folder",
    "*.container": "m, [Sx, Sy, Sz]",
    "PrepareConfig.n_points": "points",
    "StableConfig.knife_edge_rel": "× largest extent",
    "StableConfig.min_probability": "probability",
    "VerifyConfig.friction": "coefficient",
    "DedupConfig.c": "fraction of voxels",
    "DedupConfig.max_yaw_ties": "yaws",
    "DecomposeConfig.preset": "fast, default, fine",
    "DecomposeConfig.max_hulls": "hulls",
    "DecomposeConfig.max_hull_vertices": "vertices",
    "DecomposeConfig.convex_tol": "fraction of hull volume",
    "DecomposeConfig.preprocess": "off, on, auto",
    "WatertightConfig.resolution": "voxels",
    "WatertightConfig.n_views": "views",
    "WatertightConfig.face_budget": "faces",
    "WatertightConfig.max_volume_drift": "fraction of volume",
    "WatertightConfig.max_surface_dist_rel": "× largest extent",
    "WatertightConfig.min_input_coverage": "fraction of surface",
    "WatertightConfig.max_dropped_volume_frac": "fraction of volume",
    "WatertightConfig.max_input_faces": "faces",
    "WatertightConfig.max_pass_faces": "faces",
    "WatertightConfig.qa_samples": "points",
    "ScaleConfig.max_spread": "ratio",
    "ScaleConfig.draw_low": "× typical extent",
    "ScaleConfig.draw_high": "× typical extent",
    "EnvConfig.dh": "m",
    "EnvConfig.dg": "cells",
    "EnvConfig.dz": "m",
    "EnvConfig.dtheta": "rad",
    "EnvConfig.n_candidates": "rows",
    "EnvConfig.n_points": "points",
    "EnvConfig.noise_sigma": "× AABB diagonal",
    "EnvConfig.buffer_size": "objects",
    "EnvConfig.reward_scale": "return units",
    "SimConfig.friction": "coefficient",
    "SimConfig.restitution": "coefficient",
    "SimConfig.world_scale": "factor",
    "SimConfig.solver_iterations": "iterations",
    "SimConfig.contact_erp": "fraction",
    "SimConfig.linear_speed_tol": "m/s",
    "SimConfig.angular_speed_tol": "rad/s",
    "SimConfig.sleep_speed": "m/s",
    "SimConfig.sleep_spin": "rad/s",
    "SimConfig.check_every": "steps",
    "SimConfig.rest_checks": "checks",
    "SimConfig.rescan_full_fraction": "fraction of the cells",
    "SimConfig.unstable_speed": "m/s",
    "SimConfig.unstable_energy_factor": "factor",
    "TrainConfig.steps": "env steps",
    "TrainConfig.hours": "hours",
    "TrainConfig.workers": "environments",
    "TrainConfig.sync_envs": "environments",
    "TrainConfig.env_kind": "auto, local, process",
    "TrainConfig.backend": "local, ray",
    "TrainConfig.env": "mapping (EnvConfig keys)",
    "TrainConfig.net": "mapping (NetConfig keys)",
    "TrainConfig.order_net": "mapping (OrderNetConfig keys)",
    "TrainConfig.rainbow": "mapping (RainbowConfig keys)",
    "TrainConfig.lr": "Adam step size",
    "TrainConfig.batch_size": "transitions",
    "TrainConfig.n_step": "steps",
    "TrainConfig.target_update": "updates",
    "TrainConfig.learner_points": "points",
    "TrainConfig.replay_capacity": "transitions",
    "TrainConfig.replay_ratio": "transitions per env step",
    "TrainConfig.warmup_steps": "env steps",
    "TrainConfig.teacher": "method id",
    "TrainConfig.teacher_order": "order id",
    "TrainConfig.demo_steps": "env steps",
    "TrainConfig.pretrain_updates": "updates",
    "TrainConfig.teacher_mix": "fraction of episodes",
    "TrainConfig.demo_capacity": "transitions",
    "TrainConfig.demo_batch": "transitions",
    "TrainConfig.margin": "return units",
    "TrainConfig.demo_weight": "factor",
    "TrainConfig.margin_every": "updates",
    "TrainConfig.demo_anneal": "updates",
    "TrainConfig.publish_every": "updates",
    "TrainConfig.eval_every": "updates",
    "TrainConfig.eval_episodes": "sequences",
    "TrainConfig.eval_sim_mode": "full, partial, kinematic",
    "TrainConfig.init_from": "checkpoint path",
    "TrainConfig.torch_threads": "threads",
    "NetConfig.dh": "m",
    "NetConfig.n_points": "points",
    "NetConfig.n_candidates": "rows",
    "NetConfig.atoms": "atoms",
    "NetConfig.v_min": "return units",
    "NetConfig.v_max": "return units",
    "NetConfig.cnn_channels": "channels",
    "NetConfig.pool": "cells",
    "NetConfig.point_channels": "channels",
    "NetConfig.state_dim": "features",
    "NetConfig.cand_dim": "features",
    "NetConfig.head_hidden": "features",
    "NetConfig.noisy_std": "factor",
    "OrderNetConfig.dh": "m",
    "OrderNetConfig.n_points": "points",
    "OrderNetConfig.buffer_size": "objects",
    "OrderNetConfig.atoms": "atoms",
    "OrderNetConfig.v_min": "return units",
    "OrderNetConfig.v_max": "return units",
    "OrderNetConfig.cnn_channels": "channels",
    "OrderNetConfig.pool": "cells",
    "OrderNetConfig.map_dim": "features",
    "OrderNetConfig.point_channels": "channels",
    "OrderNetConfig.node_dim": "features",
    "OrderNetConfig.heads": "heads",
    "OrderNetConfig.gat_layers": "layers",
    "OrderNetConfig.head_hidden": "features",
    "OrderNetConfig.noisy_std": "factor",
    "RainbowConfig.gamma": "factor",
    "RainbowConfig.n_step": "steps",
    "RainbowConfig.batch_size": "transitions",
    "RainbowConfig.lr": "Adam step size",
    "RainbowConfig.adam_eps": "Adam ε",
    "RainbowConfig.grad_clip": "L2 norm",
    "RainbowConfig.target_update": "updates",
    "RainbowConfig.tau": "fraction",
    "RainbowConfig.alpha": "exponent",
    "RainbowConfig.beta0": "exponent",
    "RainbowConfig.beta_steps": "updates",
    "RainbowConfig.priority_eps": "priority",
    "TuneConfig.population": "weight vectors",
    "TuneConfig.iterations": "iterations",
    "TuneConfig.episodes": "sequences",
    "TuneConfig.elite": "fraction of population",
    "TuneConfig.noise": "search units",
    "TuneConfig.init_std": "search units",
    "TuneConfig.workers": "processes",
    "TuneConfig.env": "mapping (EnvConfig keys)",
    "EvalConfig.methods": "method ids",
    "EvalConfig.order": "lfss, random, joint",
    "EvalConfig.buffer": "objects",
    "EvalConfig.n": "sequences",
    "CutConfig.n_pieces": "pieces",
    "CutConfig.n_instances": "instances",
    "CutConfig.fill": "fraction of Sz",
    "CutConfig.spread": "0 to 1",
    "CutConfig.tabs": "probability",
    "CutConfig.tab_size": "× √(shared face area)",
    "CutConfig.min_volume_ratio": "× mean piece volume",
    "EvalConfig.sequences": "JSON-lines file",
    "EvalConfig.generator": "uniform, category",
    "EvalConfig.workers": "processes",
    "EvalConfig.backend": "local, ray",
    "EvalConfig.ray_address": "address",
    "EvalConfig.env": "mapping (EnvConfig keys)",
    "EvalConfig.checkpoint": "checkpoint path",
    "EvalConfig.weights": "dataset name",
    "ShapeSplitConfig.fraction": "fraction of each group's shapes",
    "EvalConfig.retries": "retries",
}

#: Meanings of fields whose docstring entry is shared with other fields and says too little
#: about each one alone (the docstring's text is used for every other field).
MEANINGS: dict[str, str] = {
    "EnvConfig.reward_scale": "Reward scale w·V(C): a successful placement of volume v earns "
                              "`reward_scale * v / V(C)`, so an episode's return is `reward_scale` times its utility.",
    "ScaleConfig.draw_low": "Lower end of the per-object draw of the largest extent, relative to the typical extent.",
    "ScaleConfig.draw_high": "Upper end of the per-object draw of the largest extent, relative to the typical extent.",
    "TrainConfig.steps": "Budget in environment steps, total over all resumes (none: no step limit).",
    "TrainConfig.hours": "Budget in wall-clock hours, total over all resumes (none: no time limit; with neither "
                         "budget, training runs until interrupted).",
    "TrainConfig.env": "EnvConfig overrides, e.g. `--set env.dg=1`; `env.sim.mode` is the training physics "
                       "(`--sim-mode`, default `partial`); `env.buffer_size=K` > 1 trains π_s jointly with π.",
    "TrainConfig.net": "NetConfig overrides, e.g. `--set net.footprint_features=false`.",
    "TrainConfig.order_net": "OrderNetConfig overrides, e.g. `--set order_net.heads=2`; refused without a buffer.",
    "TrainConfig.rainbow": "RainbowConfig overrides, e.g. `--set rainbow.gamma=0.995`.",
    "TrainConfig.lr": "Adam learning rate of the learner.",
    "TrainConfig.batch_size": "Transitions per Rainbow update.",
    "TrainConfig.n_step": "Return horizon n of the n-step targets.",
    "TrainConfig.target_update": "Copy the online network to the target network every this many updates.",
    "TrainConfig.demo_capacity": "Transitions kept in the permanent demonstration buffer.",
    "TrainConfig.demo_batch": "Demonstration transitions per large-margin term.",
    "TrainConfig.margin": "Margin m of the large-margin loss, in return units.",
    "TrainConfig.demo_weight": "Weight of the large-margin loss (0 turns it off).",
    "TrainConfig.margin_every": "Add the large-margin term to the loss of every this many updates.",
    "TrainConfig.demo_anneal": ("Updates after pretraining over which the large-margin weight falls linearly to 0 "
                                "(0 keeps `demo_weight` throughout)."),
    "TrainConfig.eval_every": "Validate every this many updates (and once when pretraining ends).",
    "TrainConfig.eval_episodes": "Validation sequences per evaluation (0 turns validation off).",
    "TrainConfig.eval_sim_mode": "Physics of the validation episodes.",
    "TrainConfig.checkpoint_every_s": "Seconds between checkpoints of the whole run.",
    "TrainConfig.log_every_s": ("Seconds between progress lines (and rows of `metrics.csv`); the first comes "
                                "after at most 5 s, demonstrations included."),
    "TrainConfig.teacher": "Demonstrating heuristic (a `*-candidates` method id), or none (`--set teacher=null`: "
                           "no demonstrations, learning starts after `warmup_steps`).",
    "TrainConfig.teacher_order": ("With a buffer: how the teacher picks the object it places (`joint`, `lfss`, "
                                  "`random`; none = joint); its picks are π_s's demonstrations."),
    "TrainConfig.pretrain_updates": "Updates on the demonstrations before the network acts.",
    "TrainConfig.teacher_mix": "Share of the episodes after the demonstrations that the teacher still plays.",
    "TrainConfig.warmup_steps": "Environment steps before learning starts when there is no teacher (with a teacher, "
                                "learning starts after `demo_steps`).",
    "TuneConfig.population": "Weight vectors sampled per iteration.",
    "TuneConfig.iterations": "Cross-entropy iterations.",
    "TuneConfig.episodes": "Fresh training sequences each weight vector plays per iteration.",
}

#: Facts about a field that its docstring does not state (how it is set, where it comes from).
NOTES: dict[str, str] = {
    "EnvConfig.container": "Taken from the dataset's manifest; a different bin is refused (the dataset was "
                           "prepared for its own).",
    "EnvConfig.dg": "Recipe hint: 1 for General.",
    "EnvConfig.buffer_size": "`train` with K > 1 trains π_s jointly with π.",
    "SimConfig.mode": "In `train`: the training physics, default `partial` (validation: `eval_sim_mode`); in "
                      "`tune`: the tuning episodes' physics, default `kinematic`.",
    "NetConfig.container": "Set from `env.container` (`--set net.container` is refused: one door).",
    "NetConfig.dh": "Set from `env.dh` (`--set net.dh` is refused).",
    "NetConfig.n_points": "Set from `env.n_points` (`--set net.n_points` is refused).",
    "NetConfig.n_candidates": "Set from `env.n_candidates` (`--set net.n_candidates` is refused).",
    "NetConfig.v_max": "Default: `env.reward_scale`.",
    "NetConfig.seed": "Set from the run's `seed` (`--set net.seed` is refused).",
    "OrderNetConfig.container": "Set from `env.container` (`--set order_net.container` is refused: one door).",
    "OrderNetConfig.dh": "Set from `env.dh` (`--set order_net.dh` is refused).",
    "OrderNetConfig.n_points": "Set from `env.n_points` (`--set order_net.n_points` is refused).",
    "OrderNetConfig.buffer_size": "Set from `env.buffer_size` (`--set order_net.buffer_size` is refused).",
    "OrderNetConfig.atoms": "Set from `net.atoms` (`--set order_net.atoms` is refused).",
    "OrderNetConfig.v_min": "Set from `net.v_min` (`--set order_net.v_min` is refused).",
    "OrderNetConfig.v_max": "Set from `net.v_max` (`--set order_net.v_max` is refused).",
    "OrderNetConfig.seed": "Set from the run's `seed` + 7 (`--set order_net.seed` is refused).",
    "RainbowConfig.lr": "Set as `--set lr` (`--set rainbow.lr` is refused: one door). RainbowConfig's own "
                        "default, 6.25e-05, applies to a `Learner` built directly in Python.",
    "RainbowConfig.batch_size": "Set as `--set batch_size` (`--set rainbow.batch_size` is refused).",
    "RainbowConfig.n_step": "Set as `--set n_step` (`--set rainbow.n_step` is refused).",
    "RainbowConfig.target_update": "Set as `--set target_update` (`--set rainbow.target_update` is refused). "
                                   "RainbowConfig's own default, 2000, applies to a `Learner` built directly in "
                                   "Python.",
    "TuneConfig.elite": "No flag: `TuneConfig(elite=...)` in Python.",
    "TuneConfig.noise": "No flag: `TuneConfig(noise=...)` in Python.",
    "TuneConfig.init_std": "No flag: `TuneConfig(init_std=...)` in Python.",
    "EvalConfig.generator": "No flag: `EvalConfig(generator=...)` in Python; `packbench sequences "
                            "--generator` writes a file for `--sequences`.",
    "EvalConfig.buffer": "The same as `--set env.buffer_size=K`.",
}


# --------------------------------------------------------------------------- docstrings
def _attributes(cls: type) -> dict[str, str]:
    """Field -> description from the Google-style ``Attributes:`` section of ``cls``'s docstring.

    An entry may name several fields (``steps / hours: ...``, ``lr, batch_size: ...``): they
    share its text. Inside an entry, ``; name: ...`` or ``. name: ...`` with ``name`` a field
    starts that field's own text.
    """
    doc = cls.__doc__ or ""
    lines = doc.splitlines()
    try:
        start = next(i for i, ln in enumerate(lines) if ln.strip() == "Attributes:")
    except StopIteration:
        return {}
    body = lines[start + 1:]
    indent = min((len(ln) - len(ln.lstrip()) for ln in body if ln.strip()), default=0)
    entries: list[tuple[list[str], str]] = []
    head = re.compile(r"^(\w+(?:\s*[/,]\s*\w+)*):\s*(.*)$")
    for ln in body:
        if not ln.strip():
            continue
        if len(ln) - len(ln.lstrip()) < indent:
            break
        m = head.match(ln[indent:]) if len(ln) - len(ln.lstrip()) == indent else None
        if m:
            entries.append(([n.strip() for n in re.split(r"[/,]", m.group(1))], m.group(2).strip()))
        elif entries:
            entries[-1] = (entries[-1][0], entries[-1][1] + " " + ln.strip())
    names = {f.name for f in dataclasses.fields(cls)}
    out: dict[str, str] = {}
    for fields, text in entries:
        # split "...; keep_evals: ..." into the entry's own part and the fields named inside it
        parts = re.split(r"(?:(?<=[;.])\s+)(\w+):\s", text)
        own, rest = parts[0], parts[1:]
        for name in fields:
            out.setdefault(name, own.strip())
        for name, sub in zip(rest[::2], rest[1::2]):
            if name in names:
                out[name] = sub.strip()
            else:  # not a field: the text continues
                for f in fields:
                    out[f] = f"{out[f]} {name}: {sub.strip()}"
    return {k: _clean(v) for k, v in out.items() if k in names}


def _clean(text: str) -> str:
    """Docstring markup as Markdown; references to the method's source text dropped."""
    text = re.sub(r":\w+:`~?([^`]+)`", lambda m: f"`{m.group(1).split('.')[-1]}`", text)
    text = text.replace("``", "`")
    text = re.sub(r"\s*\((?:SPEC|see the module docstring)[^)]*\)", "", text)
    text = text.replace("|", "\\|")
    text = text.strip()
    if text.endswith(";"):
        text = text[:-1] + "."
    return text


# --------------------------------------------------------------------------- values
def _fraction_of_pi(x: float) -> str | None:
    for den in (1, 2, 3, 4, 6, 8, 12):
        num = x * den / math.pi
        if abs(num - round(num)) < 1e-9 and round(num) > 0:
            n = round(num)
            top = "π" if n == 1 else f"{n}π"
            return top if den == 1 else f"{top}/{den}"
    return None


def fmt_value(value: Any, name: str = "") -> str:
    """A default as a user would write it (YAML spelling), with a readable form of angles."""
    from packbench.types import Container

    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Container):
        return "[" + ", ".join(f"{v:g}" for v in value.size) + "]"
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(fmt_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{}" if not value else str(value)
    if isinstance(value, float):
        text = f"{value:.6g}"
        if name.endswith("_rad") or name == "dtheta":
            deg = math.degrees(value)
            pi = _fraction_of_pi(value)
            if pi:
                text += f" ({pi})"
            elif abs(deg - round(deg)) < 1e-9:
                text += f" ({round(deg)}°)"
        elif name.endswith("time_step_s") and abs(1 / value - round(1 / value)) < 1e-9:
            text = f"1/{round(1 / value)}"
        return text
    return str(value)


def _unit(cls: type, f: dataclasses.Field) -> str:
    key = f"{cls.__name__}.{f.name}"
    if key in UNITS:
        return UNITS[key]
    if f"*.{f.name}" in UNITS:
        return UNITS[f"*.{f.name}"]
    hint = typing.get_type_hints(cls)[f.name]
    if hint is bool:
        return "true, false"
    if typing.get_origin(hint) is Literal:
        return ", ".join(map(str, typing.get_args(hint)))
    if f.metadata.get("choices"):
        return ", ".join(map(str, f.metadata["choices"]))
    for suffix, unit in (("_kg_m3", "kg/m³"), ("_m", "m"), ("_s", "s"), ("_rad", "rad"), ("_mb", "MB (10⁶ bytes)")):
        if f.name.endswith(suffix):
            return unit
    raise KeyError(f"docs/params.py: no unit for {key}; add it to UNITS")


def _nested(cls: type, f: dataclasses.Field) -> bool:
    """A field that is itself a config group with a table of its own (``stable``, ``sim``)."""
    from packbench.types import Container

    hint = typing.get_type_hints(cls)[f.name]
    return dataclasses.is_dataclass(hint) and hint is not Container


@dataclass(frozen=True)
class Row:
    """One row of a parameter table: a config field, its config path (and CLI flag), default, unit, meaning."""

    group: str
    field: str
    parameter: str
    default: str
    unit: str
    meaning: str


def rows(group_id: str) -> list[Row]:
    """The table rows of one group (nested groups such as ``env.sim`` have their own)."""
    from packbench.learned.train import TrainConfig

    g = groups()[group_id]
    docs = _attributes(g.cls)
    out = []
    for f in dataclasses.fields(g.cls):
        if _nested(g.cls, f):
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if g.cls.__name__ == "RainbowConfig" and f.name in RAINBOW_FROM_TRAIN:
            param = f"`{f.name}`"
            default = getattr(TrainConfig(), f.name)
        elif g.prefix is not None:
            param = f"`{g.prefix}{f.name}`"
        else:
            param = f"`{f.name}`"
        flag = g.flags.get(f.name)
        if flag:
            param += f" (`{flag}`)"
        meaning = MEANINGS.get(f"{g.cls.__name__}.{f.name}") or docs.get(f.name, "")
        if not meaning:
            raise KeyError(f"docs/params.py: {g.cls.__name__}.{f.name} has no description in its class's "
                           "Attributes: docstring section")
        if not meaning.endswith("."):
            meaning += "."
        note = NOTES.get(f"{g.cls.__name__}.{f.name}")
        if note:
            meaning += " " + note
        if re.match(r"[a-z][a-z'-]+[ ,.:;]", meaning):  # a plain word, not a name or a symbol
            meaning = meaning[0].upper() + meaning[1:]
        out.append(Row(group_id, f.name, param, fmt_value(default, f.name), _unit(g.cls, f), meaning))
    return out


def table(group_id: str, only: list[str] | None = None) -> str:
    """The Markdown block of a group (its ``how`` line and a table), optionally some fields only."""
    g = groups()[group_id]
    rs = rows(group_id)
    if only:
        unknown = sorted(set(only) - {r.field for r in rs})
        if unknown:
            raise KeyError(f"docs/params.py: group {group_id!r} has no field(s) {', '.join(unknown)}")
        rs = [r for r in rs if r.field in only]
    lines = [g.how, "", "| parameter | default | unit | meaning |", "|---|---|---|---|"]
    lines += [f"| {r.parameter} | {r.default} | {r.unit} | {r.meaning} |" for r in rs]
    return "\n".join(lines)


# --------------------------------------------------------------------------- blocks in pages
_BLOCK = re.compile(r"(<!-- params (?P<spec>[^>]*?) -->\n)(?P<body>.*?)(<!-- /params -->)", re.S)
_HEADING = re.compile(r"^(#{1,6})\s+(.*)$", re.M)


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _without_code(text: str) -> str:
    """``text`` with fenced code blanked out (same offsets), so a ``# comment`` is no heading."""
    return re.sub(r"```.*?```", lambda m: re.sub(r"[^\n]", " ", m.group(0)), text, flags=re.S)


def headings(text: str) -> list[tuple[int, str]]:
    """``(offset, anchor)`` of every Markdown heading outside fenced code."""
    return [(h.start(), slug(h.group(2))) for h in _HEADING.finditer(_without_code(text))]


def pages() -> list[Path]:
    """Markdown pages that may hold blocks (``parameters.md`` is generated whole)."""
    return sorted(p for p in DOCS.rglob("*.md") if p.name != "parameters.md")


def blocks(text: str) -> list[tuple[str, list[str], str, str]]:
    """``(group, fields, current body, anchor)`` of every block in a page."""
    out = []
    for m in _BLOCK.finditer(text):
        spec = m.group("spec").split()
        heads = [a for pos, a in headings(text) if pos < m.start()]
        anchor = heads[-1] if heads else ""
        out.append((spec[0], spec[1:], m.group("body"), anchor))
    return out


_RECIPES = re.compile(r"(<!-- recipes -->\n)(?P<body>.*?)(<!-- /recipes -->)", re.S)


def _flat(d: dict, prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += _flat(v, f"{prefix}{k}.")
        else:
            out.append((f"{prefix}{k}", v))
    return out


def recipes_table() -> str:
    """The built-in recipes: id, description, prepare deviations and environment hints."""
    from packbench.registry import datasets

    lines = ["| recipe | builds | `prepare:` deviations | environment hints |", "|---|---|---|---|"]
    for spec in datasets:
        recipe = spec.load()()
        prep = ", ".join(f"`{k}: {fmt_value(v)}`" for k, v in _flat(recipe.overrides.get("prepare", {}))) or "none"
        hints = ", ".join(f"`{k}: {fmt_value(v, k)}`" for k, v in sorted(_flat(recipe.env_hints))) or "none"
        lines.append(f"| `{recipe.id}` | {_clean(recipe.description)} | {prep} | {hints} |")
    return "\n".join(lines)


def render_page(text: str) -> str:
    """``text`` with every block regenerated."""
    text = _BLOCK.sub(lambda m: m.group(1) + table(m.group("spec").split()[0], m.group("spec").split()[1:])
                      + "\n" + m.group(4), text)
    return _RECIPES.sub(lambda m: m.group(1) + recipes_table() + "\n" + m.group(3), text)


def coverage() -> dict[tuple[str, str], str]:
    """``(group, field) -> "page#anchor"`` for every field shown in a block."""
    where: dict[tuple[str, str], str] = {}
    for page in pages():
        for group, fields, _, anchor in blocks(page.read_text()):
            for r in rows(group):
                if not fields or r.field in fields:
                    where.setdefault((group, r.field), f"{page.relative_to(DOCS).as_posix()}#{anchor}")
    return where


def missing() -> list[str]:
    """``Class.field`` of every parameter that no block of any page shows."""
    where = coverage()
    return [f"{groups()[g].cls.__name__}.{r.field}" for g in groups() for r in rows(g) if (g, r.field) not in where]


def parameters_page() -> str:
    """``docs/parameters.md``: every parameter, its default and the page that explains it."""
    where = coverage()
    out = ["# Parameters", "",
           "Every parameter of packbench, with its default and the page that explains it. Generated by",
           "`python docs/params.py --write` from the config dataclasses; do not edit by hand.", ""]
    for gid, g in groups().items():
        out += [f"## {g.cls.__name__}", "", g.how, "", "| parameter | default | unit | explained in |",
                "|---|---|---|---|"]
        for r in rows(gid):
            loc = where.get((gid, r.field))
            link = f"[{loc.split('#')[0]}]({loc})" if loc else "not documented"
            out.append(f"| {r.parameter} | {r.default} | {r.unit} | {link} |")
        out.append("")
    return "\n".join(out)


def stale() -> list[str]:
    """Pages whose generated parts differ from what the dataclasses give now."""
    bad = []
    for page in pages():
        text = page.read_text()
        if render_page(text) != text:
            bad.append(str(page.relative_to(ROOT)))
    param_page = DOCS / "parameters.md"
    if not param_page.exists() or param_page.read_text() != parameters_page():
        bad.append(str(param_page.relative_to(ROOT)))
    return bad


def write() -> list[str]:
    """Regenerate every block and ``parameters.md``; returns the files that changed."""
    changed = []
    for page in pages():
        text = page.read_text()
        new = render_page(text)
        if new != text:
            page.write_text(new)
            changed.append(str(page.relative_to(ROOT)))
    param_page = DOCS / "parameters.md"
    new = parameters_page()
    if not param_page.exists() or param_page.read_text() != new:
        param_page.write_text(new)
        changed.append(str(param_page.relative_to(ROOT)))
    return changed


def main(argv: list[str] | None = None) -> int:
    """Print the tables, ``--write`` them into docs/, or ``--check`` them.

    ``--check`` exits 1 when a generated block is stale or a config field is in no block.
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="regenerate the blocks in docs/ in place")
    mode.add_argument("--check", action="store_true", help="exit 1 if a generated part is out of date")
    args = ap.parse_args(argv)
    if args.write:
        for path in write():
            print(f"wrote {path}")
        return 0
    if args.check:
        bad, gaps = stale(), missing()
        for path in bad:
            print(f"{path}: out of date; run `python docs/params.py --write`")
        for name in gaps:
            print(f"{name}: in no parameter block of docs/; add it to the page of the step that reads it")
        return 1 if bad or gaps else 0
    for gid in groups():
        print(f"## {gid}\n\n{table(gid)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
