"""Headless pictures of an episode: a PNG of the final packing and a GIF of the placements.

The episode is replayed from its recorded placements (``episodes.jsonl``) in a fresh
:class:`~packbench.env.sim.PackingSim` with the run's environment config; PyBullet is
deterministic for identical inputs, so the replay reproduces the evaluated packing. Images come
from PyBullet's TinyRenderer (no display, no GPU). On a known-optimum dataset's instances,
:func:`render_beside_certificate` shows the method's final packing beside the certificate's.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["render_episode", "replay_frames", "render_beside_certificate"]


def replay_frames(dataset, env_cfg, placements, size=(480, 360)) -> list[np.ndarray]:
    """RGB frames (h, w, 3) uint8 after each placement of ``placements`` ([obj, pose, θ, x, y, z])."""
    from packbench.env.heightmap import ObjectMapCache, rotation_grid
    from packbench.env.sim import PackingSim

    thetas = rotation_grid(env_cfg.dtheta)
    meshes: dict = {}

    def provider(name, pose):
        if name not in meshes:
            meshes[name] = dataset.load_mesh(name)
        v, f = meshes[name]
        return v, f, dataset.object(name).poses[pose].transform

    cache = ObjectMapCache(provider, env_cfg.dh)
    frames = []
    with PackingSim(env_cfg.container, env_cfg.sim) as sim:
        frames.append(sim.render(*size))
        for name, pose, theta, x, y, z in placements:
            rot = int(np.argmin(np.abs(np.angle(np.exp(1j * (thetas - theta))))))
            maps = cache.get(name, int(pose), rot, float(thetas[rot]))
            T = maps.transform.copy()
            T[:3, 3] += (x, y, z)
            obj = dataset.object(name)
            body = sim.add_object(dataset.path(obj.parts_file), obj.volume, T, name)
            sim.settle(body)
            frames.append(sim.render(*size))
    return frames


def render_episode(run_dir: str | Path, sequence_id: int = 0, method: str | None = None,
                   size: tuple[int, int] = (480, 360)) -> tuple[Path, Path]:
    """Write ``render_<method>_<id>.png`` (final packing) and ``.gif`` (one frame per placement).

    Raises:
        FileNotFoundError: the run folder lacks ``run.json`` or ``episodes.jsonl``.
        ValueError: no such episode in the run (the message lists what exists).
    """
    import imageio.v2 as imageio
    from PIL import Image

    from packbench.bench.runner import load_episode_records, load_run_dataset
    from packbench.config import EnvConfig, from_dict

    run_dir = Path(run_dir)
    run = json.loads((run_dir / "run.json").read_text())
    records = load_episode_records(run_dir / "episodes.jsonl")
    if not records:
        raise FileNotFoundError(f"{run_dir / 'episodes.jsonl'}: no episode recorded")
    method = method or run["methods"][0]
    match = [r for r in records if r["method"] in (method, f"{method}-v0") and int(r["sequence_id"]) == sequence_id]
    if not match:
        known = sorted({r["method"] for r in records})
        raise ValueError(f"{run_dir}: no episode {sequence_id} of method {method!r}; methods: {', '.join(known)}")
    rec = match[0]
    env_cfg = from_dict(EnvConfig, run["env_config"])
    ds = load_run_dataset(run_dir)
    frames = replay_frames(ds, env_cfg, rec["placements"], size)
    stem = f"render_{rec['method']}_{sequence_id}"
    png, gif = run_dir / f"{stem}.png", run_dir / f"{stem}.gif"
    Image.fromarray(frames[-1]).save(png)
    imageio.mimsave(gif, frames, duration=0.4, loop=0)
    return png, gif


def certificate_frame(dataset, env_cfg, pieces: list[dict], size=(480, 360)) -> np.ndarray:
    """RGB frame (h, w, 3) uint8 of every piece at its certificate pose (no physics: the arrangement itself)."""
    from dataclasses import replace

    from packbench.env.sim import PackingSim

    with PackingSim(env_cfg.container, replace(env_cfg.sim, mode="kinematic")) as sim:
        for p in pieces:
            obj = dataset.object(p["object"])
            sim.add_object(dataset.path(obj.parts_file), obj.volume, np.asarray(p["transform"]), p["object"])
        return sim.render(*size)


def render_beside_certificate(run_dir: str | Path, sequence_id: int = 0, method: str | None = None,
                              size: tuple[int, int] = (480, 360)) -> Path | None:
    """Write ``render_<method>_<id>_certificate.png``: the method's final packing (left) beside the certificate's.

    Returns:
        the file, or None when the run's test set is not the known-optimum instances of its
        dataset (nothing to show beside).

    Raises:
        FileNotFoundError / ValueError: as :func:`render_episode`.
    """
    from PIL import Image

    from packbench.bench.runner import known_optima, load_episode_records, load_run_dataset
    from packbench.build.certificate import has_certificates, load_certificates
    from packbench.config import EnvConfig, from_dict
    from packbench.datasets.sequences import read_sequences

    run_dir = Path(run_dir)
    ds = load_run_dataset(run_dir)
    if not has_certificates(ds):
        return None
    seqs, _, _ = read_sequences(run_dir / "sequences.jsonl")
    if known_optima(ds, seqs) is None:
        return None
    run = json.loads((run_dir / "run.json").read_text())
    method = method or run["methods"][0]
    rec = next((r for r in load_episode_records(run_dir / "episodes.jsonl")
                if r["method"] in (method, f"{method}-v0") and int(r["sequence_id"]) == sequence_id), None)
    if rec is None:
        raise ValueError(f"{run_dir}: no episode {sequence_id} of method {method!r}")
    env_cfg = from_dict(EnvConfig, run["env_config"])
    left = replay_frames(ds, env_cfg, rec["placements"], size)[-1]
    right = certificate_frame(ds, env_cfg, load_certificates(ds)[2][sequence_id]["pieces"], size)
    path = run_dir / f"render_{rec['method']}_{sequence_id}_certificate.png"
    Image.fromarray(np.concatenate([left, right], axis=1)).save(path)
    return path
