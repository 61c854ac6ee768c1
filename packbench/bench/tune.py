"""Tuning the surface evaluation's weights by the cross-entropy method, on training sequences.

Noisy cross-entropy (Szita & Lőrincz 2006, who tuned Tetris evaluators the same way): each
iteration samples ``population`` weight vectors from a diagonal Gaussian, plays each on the same
``episodes`` fresh *training* sequences (never the test split), keeps the best ``elite``
fraction by mean utility, and refits the Gaussian to them, adding a decaying noise so the search
does not collapse early. The current mean is always member 0, so the best-known point is
re-measured on every iteration's sequences.

Weights are searched in units of each feature's spread: a short HM run on training sequences
measures the standard deviation of every feature over the candidates it sees, and the search
coordinates are ``theta_f = w_f * std_f / std_hm``; the search starts at HM (``theta = e_hm``).
The run's state is saved after every iteration (``<out>.state.json``) and resumes from it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from packbench._io import atomic_write_json
from packbench.config import ConfigError, RangeChecked, bounded, checked_env, config_hash, to_dict

__all__ = ["TuneConfig", "tune_surface", "smallest_footprint_cells"]


#: Physics of the tuning episodes when ``env.sim.mode`` is not given.
TUNE_SIM_MODE = "kinematic"


@dataclass(frozen=True)
class TuneConfig(RangeChecked):
    """One tuning run.

    Attributes:
        dataset: prepared dataset name or folder.
        population / iterations / episodes: CEM sizes (samples per iteration, iterations,
            training sequences per sample and iteration).
        elite: fraction of the population the Gaussian is refitted to.
        noise: extra standard deviation added after each refit, decaying linearly to 0.
        init_std: initial standard deviation of every search coordinate.
        seed: master seed (sampling and sequences).
        workers: worker processes (0 = in-process).
        env: EnvConfig overrides. Its ``sim.mode`` is the physics of the tuning episodes,
            ``kinematic`` when not given (where it matches full physics, as on BlockOut).
    """

    dataset: str = "blockout"
    population: int = bounded(20, 2)
    iterations: int = bounded(10, 1)
    episodes: int = bounded(12, 1)
    elite: float = bounded(0.25, 0.0, 1.0, lo_open=True)
    noise: float = bounded(0.1, 0.0)
    init_std: float = bounded(1.0, 0.0, lo_open=True)
    seed: int = 0
    workers: int = bounded(2, 0)
    env: dict | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        env = {} if self.env is None else self.env
        object.__setattr__(self, "env", checked_env(env, "TuneConfig.env", TUNE_SIM_MODE))

    @property
    def sim_mode(self) -> str:
        """The tuning episodes' physics, ``env.sim.mode``."""
        return self.env["sim"]["mode"]


# --------------------------------------------------------------------------- worker side
# Each worker's first argument is its PackingCore, built once by packbench.env.factory.make_core.
def _play(core, weights: list[float], reach: int, seq_json: dict, seed: int) -> float:
    from packbench.baselines.surface import SurfaceEval, SurfaceWeights
    from packbench.env.episode import run_episode
    from packbench.types import ItemSequence

    method = SurfaceEval(SurfaceWeights(tuple(weights), reach))
    return run_episode(core, method, "surface", ItemSequence.from_json(seq_json), seed).utility


def _features(core, seq_json: dict, seed: int, reach: int) -> list[list[float]]:
    """Surface features of every valid candidate HM sees on one sequence."""
    from packbench.baselines.heuristics import HeightmapMin
    from packbench.baselines.surface import surface_features
    from packbench.types import ItemSequence

    hm = HeightmapMin(action_set="candidates")
    core.reset(ItemSequence.from_json(seq_json), seed=seed)
    rows: list[np.ndarray] = []
    while not core.state.done:
        obs = core.observe("candidates", with_points=False)
        if core.state.done:
            break
        c = obs.candidates
        f = surface_features(obs.heightmap, obs.items[0].maps, c, obs.container, obs.dh, reach)
        rows.append(f[c.mask])
        core.commit(*hm.select(obs), obs)
    return np.concatenate(rows).tolist() if rows else []


# --------------------------------------------------------------------------- driver
def smallest_footprint_cells(ds, dh: float) -> int:
    """The ``reach`` of a dataset: the smallest horizontal AABB side over all poses, in cells.

    At least 1; no object can fill a gap narrower than this.
    """
    best = math.inf
    for o in ds.objects:
        ext = np.asarray(o.extents, np.float64)
        for p in o.poses:
            size = np.abs(np.asarray(p.transform)[:3, :3]) @ ext  # AABB of the rotated box (an upper bound)
            best = min(best, float(min(size[0], size[1])))
    return max(1, int(math.floor(best / dh + 1e-6)))


def _run(tasks: list, fn: str, cfg: TuneConfig, env: dict, retries: int = 2) -> dict:
    """Results of ``tasks`` by key; a crashed or timed-out task is played again (``retries``).

    Raises:
        RuntimeError: some tasks still have no result, naming one and the count.
    """
    from packbench._workers import TaskFailure, run_tasks

    out: dict = {}
    failed: dict = {}

    def on_result(key, result):
        (failed if isinstance(result, TaskFailure) else out)[key] = result

    run_tasks(f"packbench.bench.tune:{fn}", tasks, on_result, workers=cfg.workers, retries=retries,
              init_path="packbench.env.factory:make_core", init_args=(cfg.dataset, env))
    if failed:
        key, f = next(iter(failed.items()))
        raise RuntimeError(f"{len(failed)} tuning episode(s) have no result, e.g. {key}: {f.kind}: {f.reason}")
    return out


def tune_surface(cfg: TuneConfig, out: str | Path | None = None, log: Callable[[str], None] | None = None) -> dict:
    """Tune :class:`~packbench.baselines.surface.SurfaceEval` weights for ``cfg.dataset``.

    Args:
        cfg: the run.
        out: the weights file to write (JSON, :class:`~packbench.baselines.surface.SurfaceWeights`;
            default ``<data root>/tuned/surface-<dataset name>.json``, which ``eval`` then uses);
            ``<out>.state.json`` beside it holds the resumable state.
        log: progress lines (default: stderr).

    Returns:
        the written weights file's JSON, with ``path``: where it was written.

    Raises:
        ConfigError: ``<out>.state.json`` belongs to a run with other settings.
    """
    import sys

    from packbench.baselines.surface import FEATURES, SurfaceWeights
    from packbench.datasets.sequences import generate_sequences
    from packbench.datasets.store import load_dataset
    from packbench.env.factory import env_config_for, make_generator
    from packbench.paths import data_root

    log = log or (lambda m: print(m, file=sys.stderr))
    ds = load_dataset(cfg.dataset)
    out = Path(out) if out is not None else data_root() / "tuned" / f"surface-{ds.name}.json"
    env = cfg.env
    env_cfg = env_config_for(ds, env)
    reach = smallest_footprint_cells(ds, env_cfg.dh)
    gen, _ = make_generator(ds, shapes=env_cfg.shapes)
    rng_seq = np.random.SeedSequence(cfg.seed)
    state_path = out.with_name(out.name + ".state.json")
    key = config_hash({"cfg": _keyed(cfg), "content": ds.content_hash})
    state = _load_state(state_path, key)
    dim = len(FEATURES)
    if state is None:  # feature spreads from HM's candidates on two training sequences
        probe = generate_sequences(gen, 2, int(rng_seq.generate_state(1)[0]), "train")
        feats = _run([(i, (s.to_json(), cfg.seed, reach)) for i, s in enumerate(probe)], "_features", cfg, env)
        f = np.asarray([row for i in sorted(feats) for row in feats[i]], np.float64)
        spread = np.where(f.std(axis=0) > 1e-12, f.std(axis=0), 1.0) if len(f) else np.ones(dim)
        mu = np.zeros(dim)
        mu[FEATURES.index("hm")] = 1.0
        state = {"key": key, "iteration": 0, "mu": mu.tolist(), "std": [cfg.init_std] * dim,
                 "spread": spread.tolist(), "reach": reach, "history": []}
        atomic_write_json(state_path, state)
    spread = np.asarray(state["spread"])
    n_elite = max(1, int(round(cfg.elite * cfg.population)))
    for it in range(int(state["iteration"]), cfg.iterations):
        t0 = time.time()
        mu, std = np.asarray(state["mu"]), np.asarray(state["std"])
        rng = np.random.default_rng([cfg.seed, it])
        thetas = np.vstack([mu, mu + std * rng.standard_normal((cfg.population - 1, dim))])
        seqs = generate_sequences(gen, cfg.episodes, int(rng.integers(2**31)), "train")
        weights = thetas * spread[FEATURES.index("hm")] / spread  # back to feature units
        tasks = [((p, s.sequence_id), (weights[p].tolist(), reach, s.to_json(), int(1000 * it + s.sequence_id)))
                 for p in range(cfg.population) for s in seqs]
        res = _run(tasks, "_play", cfg, env)
        score = np.array([np.mean([res[(p, s.sequence_id)] for s in seqs]) for p in range(cfg.population)])
        elite = np.argsort(-score, kind="stable")[:n_elite]
        noise = cfg.noise * max(0.0, 1.0 - it / max(1, cfg.iterations - 1))
        state["mu"] = thetas[elite].mean(axis=0).tolist()
        state["std"] = (thetas[elite].std(axis=0) + noise).tolist()
        state["history"].append({"iteration": it, "mean_member": float(score[0]), "best": float(score.max()),
                                 "elite_mean": float(score[elite].mean()), "seconds": round(time.time() - t0, 1)})
        state["iteration"] = it + 1
        atomic_write_json(state_path, state)
        log(f"tune {ds.name} iteration {it + 1}/{cfg.iterations}: mean member {score[0]:.4f}, "
            f"best {score.max():.4f}, elite {score[elite].mean():.4f} ({time.time() - t0:.0f} s)")
    w = np.asarray(state["mu"]) * spread[FEATURES.index("hm")] / spread
    meta = {"tuned_on": "train split", "dataset_content_hash": ds.content_hash, "config": to_dict(cfg),
            "reach": int(state["reach"]), "history": state["history"],
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    weights = SurfaceWeights(tuple(float(x) for x in w), int(state["reach"]), ds.name, meta)
    atomic_write_json(out, weights.to_json())
    return {**weights.to_json(), "path": str(out)}


def _keyed(cfg: TuneConfig) -> dict:
    """``cfg`` as the resumable state's key records it: the mode as a field beside ``env``.

    That is the layout before the mode moved into ``env.sim.mode``, so a tuning run interrupted
    under it resumes.
    """
    d = to_dict(cfg)
    env = {**d["env"], "sim": dict(d["env"]["sim"])}
    d["sim_mode"] = env["sim"].pop("mode")
    if not env["sim"]:
        env.pop("sim")
    d["env"] = env
    return d


def _load_state(path: Path, key: str) -> dict | None:
    import json

    if not path.exists():
        return None
    try:
        state = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc}); delete it to start the tuning afresh") from exc
    if state.get("key") != key:
        raise ConfigError(f"{path}: the state of a tuning run with other settings or another build of the "
                          "dataset; delete it or write to another file")
    return state
