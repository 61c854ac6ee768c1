"""The learned placement policy ``ours`` (docs/method/policies.md): greedy candidate-Q over the candidate set.

Which weights: ``checkpoint=PATH`` (a ``.pt``/``.json`` pair written by
:func:`~packbench.learned.checkpoint.save_checkpoint`: a policy, or a training checkpoint whose
``online`` network is used), else the shipped weights of the dataset the policy is evaluated
on, ``packbench/learned/weights/<dataset name>.pt``. The registry and the runner build ``ours``
through :meth:`LearnedPolicy.for_dataset`, which receives that dataset; a dataset without
shipped weights is an error (train them, or pass a checkpoint).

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
from packbench.datasets.store import PreparedDataset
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


class LearnedPolicy:
    """Registered method ``ours``.

    Args:
        checkpoint: checkpoint stem or file (``.pt`` or ``.json``).
        env_config: the environment the policy acts in; the checkpoint must fit it.
        device: torch device for inference.
        name: method name reported in results.

    Raises:
        CheckpointMismatchError: the checkpoint does not fit the environment; the message names
            each differing key with both values.
        CheckpointError: no readable checkpoint at ``checkpoint``.
    """

    action_set = "candidates"
    needs_points = True
    #: the run settings the benchmark runner passes to :meth:`for_dataset` (see ``Method``)
    run_settings = ("checkpoint", "env_config")

    def __init__(self, checkpoint: str | Path, env_config: EnvConfig, device: str = "cpu", name: str = "ours"):
        import torch

        torch.set_num_threads(1)
        self.name, self.device = name, torch.device(device)
        self.env_config = env_config
        self.expected = policy_config(self.env_config)
        self._load(Path(checkpoint))

    @classmethod
    def for_dataset(cls, dataset: PreparedDataset, checkpoint: str | Path | None = None,
                    env_config: EnvConfig | None = None, weights_dir: str | Path | None = None,
                    **kwargs) -> "LearnedPolicy":
        """The policy evaluated on ``dataset``: ``checkpoint`` if given, else the dataset's shipped weights.

        Args:
            dataset: the prepared dataset the policy acts on; its manifest name selects the
                shipped weights ``<weights_dir>/<name>.{pt,json}``.
            checkpoint: an explicit checkpoint (e.g. trained on another dataset with the same
                container, Δh, Δθ, N and P); None = the shipped weights.
            env_config: the environment; None = the dataset's own (its container and recipe hints).
            weights_dir: where shipped weights live (default :data:`WEIGHTS_DIR`; tests point it elsewhere).
            **kwargs: ``device``, ``name``.

        Raises:
            CheckpointError: no checkpoint was given and none is shipped for the dataset.
            CheckpointMismatchError: the checkpoint does not fit the environment.
        """
        if env_config is None:
            from packbench.env.factory import env_config_for

            env_config = env_config_for(dataset)
        if checkpoint is None:
            from packbench.learned.checkpoint import CheckpointError

            root = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
            shipped = shipped_weights(root)
            if dataset.name not in shipped:
                raise CheckpointError(f"{root}: no shipped weights for dataset {dataset.name!r} (have: "
                                      f"{', '.join(shipped) or 'none'}); train them with `packbench train "
                                      f"--dataset {dataset.name}` or pass a checkpoint")
            checkpoint = shipped[dataset.name]
        return cls(checkpoint, env_config, **kwargs)

    @classmethod
    def from_network(cls, net, env_config: EnvConfig, name: str = "ours") -> "LearnedPolicy":
        """Wrap an in-memory :class:`CandidateQNet` (used for evaluation during training)."""
        self = cls.__new__(cls)
        self.name, self.device, self.env_config = name, next(net.parameters()).device, env_config
        self.expected, self.net, self.source = policy_config(env_config), net, None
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
        """What this policy's decisions depend on besides its id.

        A short hash of the loaded checkpoint's recorded SHA-256 (of the parameters for a wrapped
        in-memory network). Run folders compare it so episodes of different weights never mix.
        """
        import hashlib

        if self.source is not None:
            sha = self.meta["weights_sha256"]
        else:
            h = hashlib.sha256()
            for t in self.net.state_dict().values():
                h.update(t.detach().cpu().numpy().tobytes())
            sha = h.hexdigest()
        return hashlib.sha256(sha.encode()).hexdigest()[:16]

    def describe(self) -> dict:
        """Where the weights came from (for run records)."""
        return {"checkpoint": str(self.source) if self.source else None,
                "meta_extra": json.loads(json.dumps(getattr(self, "meta", {}).get("extra", {})))}
