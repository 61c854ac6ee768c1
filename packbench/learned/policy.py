"""The learned placement policy ``ours`` (docs/method/policies.md): greedy candidate-Q over the candidate set.

Which weights: ``checkpoint=PATH`` (a ``.pt``/``.json`` pair written by
:func:`~packbench.learned.checkpoint.save_checkpoint`: a policy, or a training checkpoint whose
``online`` network is used), else the shipped weights ``packbench/learned/weights/<dataset>.pt``.
The runner constructs ``ours`` with the environment config only, so the dataset is found this
way: ``dataset=NAME`` when given; else the shipped checkpoints whose saved config fits the
environment — one fit is loaded at construction (so a bad setup fails before any episode), and
when several fit (e.g. General and Kitchen share Δθ = π/4) the first ``select`` picks the one
whose recorded object names contain the arriving object.

Every load runs :func:`~packbench.learned.checkpoint.load_checkpoint` with
``weights_only=True`` and refuses a checkpoint whose saved config (container, Δh, Δθ and the
rotation set, N, points, dataset schema version) differs from the environment, naming each
differing key. Inference is greedy (noisy layers off, ``eval()``), single-threaded
(``torch.set_num_threads(1)``: evaluation runs one policy per worker process), deterministic.

Buffered K > 1 (the learned ordering policy π_s is not implemented yet): every slot's candidates are scored
in one batched forward and the best Q over all slots wins (ties: the earlier slot, then the
earlier row) — the placement Q doubles as a greedy ordering score.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from packbench.config import EnvConfig, to_dict
from packbench.types import Observation

__all__ = ["LearnedPolicy", "policy_config", "shipped_weights", "WEIGHTS_DIR"]

#: Shipped checkpoints: ``<dataset>.pt`` + ``<dataset>.json``.
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


def policy_config(env_cfg: EnvConfig, net_cfg: Any = None) -> dict:
    """The config a policy's weights depend on, as saved with (and checked against) checkpoints.

    Args:
        env_cfg: the environment the weights are trained for / used in.
        net_cfg: the :class:`~packbench.learned.networks.NetConfig` (saved, never compared:
            the architecture is read back from the checkpoint).

    Returns:
        ``{"env": {container [m], dh [m], dtheta [rad], rotations [rad], n_candidates, n_points},
        "dataset_schema_version": int[, "net": {...}]}``.
    """
    from packbench.datasets.store import SCHEMA_VERSION
    from packbench.env.heightmap import rotation_grid

    cfg = {
        "env": {
            "container": env_cfg.container.to_list(),
            "dh": float(env_cfg.dh),
            "dtheta": float(env_cfg.dtheta),
            "rotations": [float(t) for t in rotation_grid(env_cfg.dtheta)],
            "n_candidates": int(env_cfg.n_candidates),
            "n_points": int(env_cfg.n_points),
        },
        "dataset_schema_version": int(SCHEMA_VERSION),
    }
    if net_cfg is not None:
        cfg["net"] = to_dict(net_cfg)
    return cfg


def shipped_weights(weights_dir: Path | None = None) -> dict[str, Path]:
    """``{dataset name: checkpoint stem}`` of the shipped checkpoints (both files present)."""
    root = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    return {p.stem: p.with_suffix("") for p in sorted(root.glob("*.json")) if p.with_suffix(".pt").exists()}


def _fits(stem: Path, expected: dict) -> list:
    from packbench.learned.checkpoint import config_differences, read_checkpoint_meta

    return config_differences(read_checkpoint_meta(stem).get("config", {}), expected)


class LearnedPolicy:
    """Registered method ``ours``.

    Args:
        checkpoint: checkpoint stem or file; None = the shipped weights for the dataset.
        env_config: the environment the policy acts in (default :class:`EnvConfig`).
        device: torch device for inference.
        dataset: dataset name selecting the shipped weights (None: found as described in the
            module docstring).
        name: method name reported in results.
        weights_dir: where shipped weights live (tests point this elsewhere).

    Raises:
        CheckpointMismatchError: the checkpoint (or every shipped one) does not fit the
            environment; the message names each differing key with both values.
        FileNotFoundError: no checkpoint at ``checkpoint`` / no shipped weights for ``dataset``.
    """

    action_set = "candidates"
    needs_points = True

    def __init__(self, checkpoint: str | Path | None = None, env_config: EnvConfig | None = None,
                 device: str = "cpu", dataset: str | None = None, name: str = "ours",
                 weights_dir: str | Path | None = None):
        import torch

        from packbench.learned.checkpoint import CheckpointMismatchError

        torch.set_num_threads(1)
        self.name, self.device = name, torch.device(device)
        self.env_config = env_config or EnvConfig()
        self.expected = policy_config(self.env_config)
        self.net = None
        self.source: Path | None = None
        self._choices: dict[str, Path] = {}
        if checkpoint is not None:
            self._load(Path(checkpoint))
            return
        shipped = shipped_weights(weights_dir)
        if dataset is not None:
            if dataset not in shipped:
                raise FileNotFoundError(f"{Path(weights_dir or WEIGHTS_DIR)}: no shipped weights for dataset "
                                        f"{dataset!r} (have: {', '.join(shipped) or 'none'}); train one with "
                                        f"`packbench train --dataset {dataset}` or pass a checkpoint")
            shipped = {dataset: shipped[dataset]}
        diffs = {k: _fits(p, self.expected) for k, p in shipped.items()}
        fit = {k: shipped[k] for k, d in diffs.items() if not d}
        if not fit:
            why = "; ".join(f"{k}: " + ", ".join(f"{key} saved {s!r} expected {e!r}" for key, s, e in d)
                            for k, d in diffs.items()) or "no shipped weights at all"
            raise CheckpointMismatchError(f"{Path(weights_dir or WEIGHTS_DIR)}: no shipped checkpoint fits "
                                          f"this environment ({why})")
        if len(fit) == 1:
            self._load(next(iter(fit.values())))
        else:
            self._choices = fit

    @classmethod
    def from_network(cls, net, env_config: EnvConfig, name: str = "ours") -> "LearnedPolicy":
        """Wrap an in-memory :class:`CandidateQNet` (used for evaluation during training)."""
        self = cls.__new__(cls)
        self.name, self.device, self.env_config = name, next(net.parameters()).device, env_config
        self.expected, self.net, self.source, self._choices = policy_config(env_config), net, None, {}
        return self

    def _load(self, path: Path) -> None:
        from packbench.learned.checkpoint import load_checkpoint, read_checkpoint_meta
        from packbench.learned.networks import CandidateQNet, NetConfig

        state, saved = load_checkpoint(path, expected_config=self.expected, map_location=str(self.device))
        if "net" not in saved:
            raise ValueError(f"{path}: checkpoint config lacks the network description 'net'")
        net = CandidateQNet(NetConfig.from_dict(saved["net"])).to(self.device)
        net.load_state_dict(state["online"] if "online" in state else state)
        self.net = net.eval()
        self.source = Path(path)
        self.meta = read_checkpoint_meta(path)

    def _choose(self, obj: str) -> None:
        from packbench.learned.checkpoint import read_checkpoint_meta

        for stem in self._choices.values():
            if obj in read_checkpoint_meta(stem).get("extra", {}).get("dataset_objects", []):
                self._load(stem)
                return
        raise ValueError(f"none of the shipped checkpoints fitting this environment "
                         f"({', '.join(self._choices)}) was trained on object {obj!r}; pass dataset= or checkpoint=")

    def reset(self, seed: int | None = None) -> None:
        """Nothing to reset: the greedy policy is deterministic."""

    def select(self, obs: Observation) -> tuple[int, int]:
        """``(slot, row)`` of the highest Q over every slot's valid candidates; ``(0, -1)`` if none."""
        import torch

        sets = obs.candidates_per_item or (obs.candidates,)
        clouds = obs.points_per_item or (obs.points,)
        live = [k for k, c in enumerate(sets) if c.mask.any()]
        if not live:
            return 0, -1
        if self.net is None:
            self._choose(obs.buffer[0].object)
        dev = self.device
        hm = torch.from_numpy(np.repeat(obs.heightmap[None].astype(np.float32), len(live), axis=0)).to(dev)
        pts = torch.from_numpy(np.stack([clouds[k] for k in live]).astype(np.float32)).to(dev)
        cand = torch.from_numpy(np.stack([sets[k].actions for k in live]).astype(np.float32)).to(dev)
        mask = torch.from_numpy(np.stack([sets[k].mask for k in live])).to(dev)
        was_training = self.net.training
        self.net.eval()
        try:
            with torch.no_grad():
                q = self.net(hm, pts, cand, mask)[1].cpu().numpy()
        finally:
            self.net.train(was_training)
        best = int(np.argmax(q.reshape(-1)))  # row-major: earlier slot, then earlier row wins ties
        return live[best // q.shape[1]], best % q.shape[1]

    def weights_identity(self) -> str:
        """What this policy's decisions depend on besides its id: a short hash of the recorded
        SHA-256 of every checkpoint it may use (the loaded one, or each shipped one it picks from by
        object). Run folders compare it so episodes of different weights are never mixed."""
        import hashlib

        from packbench.learned.checkpoint import read_checkpoint_meta

        if self.source is not None:
            shas = [self.meta["weights_sha256"]]
        elif self._choices:
            shas = sorted(read_checkpoint_meta(stem)["weights_sha256"] for stem in self._choices.values())
        else:  # wrapped in-memory network: hash its parameters
            h = hashlib.sha256()
            for t in self.net.state_dict().values():
                h.update(t.detach().cpu().numpy().tobytes())
            shas = [h.hexdigest()]
        return hashlib.sha256("\n".join(shas).encode()).hexdigest()[:16]

    def describe(self) -> dict:
        """Where the weights came from (for run records)."""
        return {"checkpoint": str(self.source) if self.source else None,
                "choices": {k: str(v) for k, v in self._choices.items()},
                "meta_extra": json.loads(json.dumps(getattr(self, "meta", {}).get("extra", {})))}
