"""The learned methods (docs/method/policies.md): ``ours``, ``lfss-ours`` and ``pis-blbf``.

``ours`` is π_s & π (with a buffer the ordering policy π_s picks the object, the placement
policy π places it), ``lfss-ours`` LFSS & π, ``pis-blbf`` π_s & BLBF.

The placement policy π is greedy candidate-Q over the candidate set. Which weights:
``checkpoint=PATH`` (a ``.pt``/``.json`` pair written by
:func:`~packbench.learned.checkpoint.save_checkpoint`: a policy, or a training checkpoint whose
``online`` network is used), else the shipped weights of the dataset the policy is evaluated
on, ``packbench/learned/weights/<dataset name>.pt`` — in another action space than the
candidates (``EnvConfig.action_space``, the ablations ``ours-complete``, ``ours-inline``,
``ours-orientation``, ``ours-heuristics``) ``<dataset name>-<action space>.pt``
(:func:`weights_name`); there is no fallback to the candidates' weights. The registry and the runner build these
methods through their ``for_dataset`` constructors, which receive that dataset; a dataset
without shipped weights is an error (train them, or pass a checkpoint).

With a buffer (K > 1) the ordering policy π_s (:mod:`packbench.learned.ordering`) picks the
object; its weights lie beside the placement weights, ``<stem>-order.{pt,json}`` (shipped:
``weights/<dataset>-order``). ``ours`` and ``pis-blbf`` with K > 1 and no such pair are an
error naming the file and the command that trains it; there is no fallback ordering.

Every load runs :func:`~packbench.learned.checkpoint.load_checkpoint` with
``weights_only=True`` and refuses a checkpoint whose saved config (container, Δh, Δθ and the
rotation set, N, points, dataset schema version; for π_s also a trained K below the buffer's)
differs from the environment, naming each differing key; the action space is one of those keys,
so weights trained in one space are refused in another. Inference is greedy (noisy layers
off, ``eval()``), single-threaded (``torch.set_num_threads(1)``: evaluation runs one policy per
worker process), deterministic.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from packbench.config import EnvConfig, to_dict
from packbench.datasets.store import PreparedDataset
from packbench.types import Observation

__all__ = ["LearnedPolicy", "LearnedOrderHeuristic", "policy_config", "shipped_weights", "learned_order_for",
           "weights_name", "transfer_weights", "transfer_env", "WEIGHTS_DIR", "ORDERINGS", "TRANSFER_ADAPTABLE"]

#: Shipped checkpoints: ``<dataset>.pt`` + ``<dataset>.json``, π_s beside as ``<dataset>-order.{pt,json}``.
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

#: how :class:`LearnedPolicy` picks the buffered object: the learned π_s, or largest volume first
ORDERINGS = ("pi_s", "lfss")

#: K the method trains π_s with (the buffer size suggested when ordering weights are missing)
TRAIN_BUFFER = 10


def policy_config(env_cfg: EnvConfig, net_cfg: Any = None) -> dict:
    """The config a policy's weights depend on, as saved with (and checked against) checkpoints.

    Args:
        env_cfg: the environment the weights are trained for / used in.
        net_cfg: the :class:`~packbench.learned.networks.NetConfig` (saved, never compared:
            the architecture is read back from the checkpoint).

    Returns:
        ``{"env": {container [m], dh [m], dtheta [rad], rotations [rad], n_candidates, n_points,
        action_space}, "dataset_schema_version": int[, "net": {...}]}``. (A checkpoint saved
        before ``action_space`` was recorded reads back as ``"candidates"``,
        :func:`~packbench.learned.checkpoint.read_checkpoint_meta`.)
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
            "action_space": str(env_cfg.action_space),
        },
        "dataset_schema_version": int(SCHEMA_VERSION),
    }
    if net_cfg is not None:
        cfg["net"] = to_dict(net_cfg)
    return cfg


def weights_name(dataset: str, action_space: str = "candidates") -> str:
    """The shipped weights' name of a dataset's policy in an action space.

    ``<dataset>`` on the candidates, ``<dataset>-<space>`` in another action space
    (``blockout-inline``).
    """
    return dataset if action_space == "candidates" else f"{dataset}-{action_space}"


def shipped_weights(weights_dir: Path | None = None, ablations: bool = True) -> dict[str, Path]:
    """``{weights name: checkpoint stem}`` of the shipped placement checkpoints (both files present).

    A name is :func:`weights_name`'s (``blockout``, ``blockout-inline``). Ordering weights
    (``<name>-order``) are not listed: they belong to the placement weights of their name. With
    ``ablations=False`` only the candidate-set weights are listed (those a transfer run uses):
    the weights whose saved config records ``env.action_space`` ``candidates`` (or none: the
    weights from before the ablations existed).
    """
    from packbench.learned.ordering import ORDER_SUFFIX

    root = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    return {p.stem: p.with_suffix("") for p in sorted(root.glob("*.json"))
            if p.with_suffix(".pt").exists() and not p.stem.endswith(ORDER_SUFFIX)
            and (ablations or _saved_action_space(p) == "candidates")}


def _saved_action_space(meta_path: Path) -> str:
    """The action space a checkpoint's JSON sidecar records (``candidates`` where it records none)."""
    from packbench.learned.checkpoint import read_checkpoint_meta

    return read_checkpoint_meta(meta_path.with_suffix("")).get("config", {}).get("env", {}).get(
        "action_space", "candidates")


#: environment settings a transfer run (``eval --weights NAME``) takes from the weights' saved
#: config when the target dataset's differ: the candidate set's rotation step and the policy's
#: input sizes, which change what the policy sees and chooses from, not the problem. The
#: container, Δh and the dataset schema are the problem and its data: a difference there is refused.
TRANSFER_ADAPTABLE = ("dtheta", "n_candidates", "n_points")


def transfer_weights(name: str, dataset: PreparedDataset, env_overrides: dict,
                     weights_dir: str | Path | None = None) -> tuple[Path, dict, dict]:
    """The shipped weights of dataset ``name`` for a run on another dataset, and the environment they need.

    Args:
        name: the dataset whose shipped weights are used (``--weights general``).
        dataset: the dataset the run is on.
        env_overrides: the run's EnvConfig overrides; a key of :data:`TRANSFER_ADAPTABLE` set here
            (by the user) is never changed: when it differs from the weights' the checkpoint
            load refuses it, naming the key.
        weights_dir: where shipped weights live (default :data:`WEIGHTS_DIR`).

    Returns:
        ``(checkpoint stem, overrides, adapted)``: ``overrides`` are ``env_overrides`` with each
        :data:`TRANSFER_ADAPTABLE` setting the user did not set and whose value for ``dataset``
        (its recipe hint or the default) differs from the weights' saved one replaced by the
        weights' value; ``adapted`` is ``{key: {"dataset": value, "weights": value}}`` of those.

    Raises:
        CheckpointError: no shipped weights of ``name`` (the message lists those there are).
    """
    from packbench.learned.checkpoint import CheckpointError

    root = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    shipped = shipped_weights(root, ablations=False)
    if name not in shipped:
        raise CheckpointError(f"--weights {name}: no shipped weights of dataset {name!r} in {root} (have: "
                              f"{', '.join(shipped) or 'none'})")
    stem = shipped[name]
    return (stem, *transfer_env(stem, dataset, env_overrides))


def transfer_env(checkpoint: str | Path, dataset: PreparedDataset, env_overrides: dict) -> tuple[dict, dict]:
    """The environment a checkpoint needs on ``dataset``: :data:`TRANSFER_ADAPTABLE` taken from it.

    Args:
        checkpoint: a checkpoint stem (shipped weights or a run's ``checkpoints/best``).
        dataset: the dataset the run is on.
        env_overrides: the run's EnvConfig overrides; a key of :data:`TRANSFER_ADAPTABLE` set here
            is never changed (the checkpoint load then refuses a value it was not trained with).

    Returns:
        ``(overrides, adapted)`` as :func:`transfer_weights` describes them.

    Raises:
        CheckpointError: the checkpoint's metadata is missing or unreadable.
    """
    from packbench.env.factory import env_config_for
    from packbench.learned.checkpoint import _same, read_checkpoint_meta

    saved = read_checkpoint_meta(checkpoint).get("config", {}).get("env", {})
    current = env_config_for(dataset, env_overrides)
    overrides, adapted = dict(env_overrides), {}
    for key in TRANSFER_ADAPTABLE:
        if key in env_overrides or key not in saved:
            continue
        have = getattr(current, key)
        if not _same(have, saved[key]):
            overrides[key] = saved[key]
            adapted[key] = {"dataset": have, "weights": saved[key]}
    return overrides, adapted


def learned_order_for(placement: str | Path, env_config: EnvConfig, method: str, dataset: str | None = None,
                      device: str = "cpu"):
    """π_s for a buffer of ``env_config.buffer_size`` objects, loaded from beside ``placement``.

    Args:
        placement: the placement checkpoint stem; π_s is read from ``<placement>-order``.
        env_config: the environment (its container, Δh, Δθ, N, P and K are checked).
        method: the method that needs π_s (named in the error).
        dataset: the dataset's name (named in the training command of the error).
        device: torch device.

    Returns:
        A :class:`~packbench.learned.ordering.LearnedOrder`.

    Raises:
        CheckpointError: no ordering weights there; the message names the file and how to train them.
        CheckpointMismatchError: they do not fit the environment (each differing key named).
    """
    from packbench.learned.checkpoint import CheckpointError, checkpoint_paths
    from packbench.learned.ordering import LearnedOrder, load_order_net, order_weights_path

    stem = order_weights_path(placement)
    pt, js = checkpoint_paths(stem)
    k = int(env_config.buffer_size)
    if not (pt.exists() and js.exists()):
        where = f" --dataset {dataset}" if dataset else ""
        raise CheckpointError(
            f"{stem}.{{pt,json}}: no ordering weights (π_s), which {method!r} needs to pick from a buffer of K = {k}; "
            f"train them with `packbench train{where} --set env.buffer_size={max(k, TRAIN_BUFFER)}` (π_s and π are "
            "trained together) and pass its checkpoint (--checkpoint), or evaluate at --buffer 1")
    net, meta = load_order_net(stem, policy_config(env_config), k, map_location=str(device))
    return LearnedOrder(net, stem, meta["weights_sha256"])


class LearnedPolicy:
    """Registered methods ``ours`` (π_s picks, π places) and ``lfss-ours`` (LFSS picks, π places).

    Args:
        checkpoint: placement checkpoint stem or file (``.pt`` or ``.json``); with
            ``ordering="pi_s"`` and K > 1, π_s is read from ``<stem>-order``.
        env_config: the environment the policy acts in; the checkpoints must fit it.
        device: torch device for inference.
        name: method name reported in results.
        ordering: how the buffered object is picked when K > 1, one of :data:`ORDERINGS`
            (``pi_s``: the learned ordering policy; ``lfss``: largest volume first). With K = 1
            there is nothing to pick and no ordering weights are read.
        dataset: the dataset's name, for the training command of a missing-weights error.
        action_space: the action space this method acts in (``ours-inline``: ``"inline"``);
            None = whatever ``env_config.action_space`` is (``ours``). Given, it must equal
            ``env_config.action_space``: the method does not change the run's environment.

    Raises:
        CheckpointMismatchError: a checkpoint does not fit the environment; the message names
            each differing key with both values.
        CheckpointError: no readable checkpoint at ``checkpoint`` (or, for π_s, at ``<stem>-order``).
        ValueError: an unknown ``ordering``, or ``action_space`` differs from the environment's.
    """

    action_set = "candidates"
    needs_points = True
    #: the run settings the benchmark runner passes to :meth:`for_dataset` (see ``Method``); not
    #: ``order``: the ordering is part of the method, so ``--order`` is refused for it
    run_settings = ("checkpoint", "env_config")

    def __init__(self, checkpoint: str | Path, env_config: EnvConfig, device: str = "cpu", name: str = "ours",
                 ordering: str = "pi_s", dataset: str | None = None, action_space: str | None = None):
        import torch

        if ordering not in ORDERINGS:
            raise ValueError(f"LearnedPolicy: unknown ordering {ordering!r}; known: {', '.join(ORDERINGS)}")
        _check_space(name, action_space, env_config)
        torch.set_num_threads(1)
        self.name, self.device = name, torch.device(device)
        self.env_config = env_config
        self.expected = policy_config(self.env_config)
        self._load(Path(checkpoint))
        self.order = None
        if env_config.buffer_size > 1:
            if ordering == "lfss":
                from packbench.baselines.ordering import LFSS

                self.order = LFSS()
            else:
                self.order = learned_order_for(self.source, env_config, name, dataset, device)

    @classmethod
    def for_dataset(cls, dataset: PreparedDataset, checkpoint: str | Path | None = None,
                    env_config: EnvConfig | None = None, weights_dir: str | Path | None = None,
                    **kwargs) -> "LearnedPolicy":
        """The policy evaluated on ``dataset``: ``checkpoint`` if given, else the dataset's shipped weights.

        Args:
            dataset: the prepared dataset the policy acts on; its manifest name selects the
                shipped weights ``<weights_dir>/<name>.{pt,json}`` (and ``<name>-order`` for π_s).
            checkpoint: an explicit checkpoint (e.g. trained on another dataset with the same
                container, Δh, Δθ, N and P); None = the shipped weights.
            env_config: the environment; None = the dataset's own (its container and recipe hints).
            weights_dir: where shipped weights live (default :data:`WEIGHTS_DIR`; tests point it elsewhere).
            **kwargs: ``device``, ``name``, ``ordering``, ``action_space``.

        Raises:
            CheckpointError: no checkpoint was given and none is shipped for the dataset in
                the environment's action space (the message names the weights that exist).
            CheckpointMismatchError: the checkpoint does not fit the environment.
            ValueError: the method's ``action_space`` is not the environment's.
        """
        if env_config is None:
            from packbench.env.factory import env_config_for

            env_config = env_config_for(dataset)
        _check_space(kwargs.get("name", "ours"), kwargs.get("action_space"), env_config)
        if checkpoint is None:
            from packbench.learned.checkpoint import CheckpointError

            root = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
            shipped = shipped_weights(root)
            space = env_config.action_space
            want = weights_name(dataset.name, space)
            if want not in shipped:
                where = "" if space == "candidates" else f" in action space {space!r} ({want!r})"
                how = "" if space == "candidates" else f" --set env.action_space={space} --export DIR"
                raise CheckpointError(f"{root}: no shipped weights for dataset {dataset.name!r}{where} "
                                      f"(have: {', '.join(shipped) or 'none'}); train them with `packbench train "
                                      f"--dataset {dataset.name}{how}` and pass the result with --checkpoint PATH, "
                                      f"or evaluate another dataset's weights explicitly with --weights NAME "
                                      f"(a transfer run, recorded as such)")
            checkpoint = shipped[want]
        return cls(checkpoint, env_config, dataset=dataset.name, **kwargs)

    @classmethod
    def from_network(cls, net, env_config: EnvConfig, name: str = "ours", order=None) -> "LearnedPolicy":
        """Wrap an in-memory :class:`CandidateQNet` (used for evaluation during training).

        Args:
            net: the placement network.
            env_config: the environment it acts in.
            name: method name.
            order: the :class:`~packbench.baselines.base.OrderPolicy` that picks the object when
                ``env_config.buffer_size > 1`` (e.g. a :class:`~packbench.learned.ordering.LearnedOrder`
                around the ordering network being trained); required there.

        Raises:
            ValueError: K > 1 without ``order``.
        """
        if env_config.buffer_size > 1 and order is None:
            raise ValueError(f"LearnedPolicy.from_network: a buffer of K = {env_config.buffer_size} needs an "
                             "ordering policy (order=...)")
        self = cls.__new__(cls)
        self.name, self.device, self.env_config = name, next(net.parameters()).device, env_config
        self.expected, self.net, self.source, self.order = policy_config(env_config), net, None, order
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
        """Start an episode (the ordering rule's; the greedy policies are deterministic)."""
        if self.order is not None:
            self.order.reset(seed)

    def select(self, obs: Observation) -> tuple[int, int]:
        """``(slot, row)``: the slot the ordering picks (0 when K = 1), then its highest-Q valid candidate.

        Row -1 when the picked object has no valid candidate (the orderings pick one that has,
        while any has).

        Raises:
            ValueError: more buffered objects than the policy was built for (no ordering).
        """
        import torch

        sets = obs.candidates_per_item or (obs.candidates,)
        clouds = obs.points_per_item or (obs.points,)
        slot = 0
        if len(sets) > 1:
            if self.order is None:
                raise ValueError(f"{self.name}: {len(sets)} buffered objects, but the policy was built for "
                                 f"buffer_size {self.env_config.buffer_size}")
            slot = int(self.order.choose(obs))
        if not sets[slot].mask.any():
            return slot, -1
        dev = self.device
        args = [torch.from_numpy(np.asarray(a)[None]).to(dev)
                for a in (obs.heightmap.astype(np.float32), clouds[slot].astype(np.float32),
                          sets[slot].actions.astype(np.float32), sets[slot].mask)]
        was_training = self.net.training
        self.net.eval()
        try:
            with torch.no_grad():
                q = self.net(*args)[1][0].cpu().numpy()
        finally:
            self.net.train(was_training)
        return slot, int(np.argmax(q))  # the first maximum: the earlier row wins ties

    def weights_identity(self) -> str:
        """What this policy's decisions depend on besides its id.

        A short hash of the loaded checkpoint's recorded SHA-256 (of the parameters for a wrapped
        in-memory network), and of π_s's when it picks the object. Run folders compare it so
        episodes of different weights never mix.
        """
        import hashlib

        sha = self.meta["weights_sha256"] if self.source is not None else _parameters_sha(self.net)
        sha += _order_sha(self.order)
        return hashlib.sha256(sha.encode()).hexdigest()[:16]

    def describe(self) -> dict:
        """Where the weights came from (for run records)."""
        return {"checkpoint": str(self.source) if self.source else None,
                "order": getattr(self.order, "name", None),
                "order_checkpoint": str(getattr(self.order, "source", None) or "") or None,
                "meta_extra": json.loads(json.dumps(getattr(self, "meta", {}).get("extra", {})))}


def _check_space(name: str, action_space: str | None, env_config: EnvConfig) -> None:
    """Refuse a method bound to one action space in an environment of another (no silent switch)."""
    if action_space is not None and action_space != env_config.action_space:
        raise ValueError(f"{name} acts in action space {action_space!r}, but the environment's is "
                         f"{env_config.action_space!r}: add --set env.action_space={action_space}")


def _parameters_sha(net) -> str:
    import hashlib

    h = hashlib.sha256()
    for t in net.state_dict().values():
        h.update(t.detach().cpu().numpy().tobytes())
    return h.hexdigest()


def _order_sha(order) -> str:
    """The SHA-256 of a learned ordering's weights; "" for a rule (LFSS) or none (K = 1)."""
    from packbench.learned.ordering import LearnedOrder

    if not isinstance(order, LearnedOrder):
        return ""
    return order.weights_sha256 or _parameters_sha(order.net)


class LearnedOrderHeuristic:
    """Registered method ``pis-blbf``: π_s picks the buffered object, a heuristic places it.

    Args:
        placement: the placing heuristic (a :class:`~packbench.baselines.base.ScoredMethod` or
            any method with an ``order`` attribute it consults when K > 1).
        order: π_s (None when K = 1: nothing to pick).
        name: method name reported in results.
    """

    #: π_s reads every buffered object's cloud
    needs_points = True
    run_settings = ("checkpoint", "env_config")
    #: the checkpoint holds π_s, used only with a buffer (at K = 1 the method is its heuristic)
    weights_need_buffer = True

    def __init__(self, placement, order, name: str = "pis-blbf"):
        self.placement, self.order, self.name = placement, order, name
        self.placement.order = order
        self.action_set = placement.action_set

    @classmethod
    def for_dataset(cls, dataset: PreparedDataset, heuristic: str = "blbf", checkpoint: str | Path | None = None,
                    env_config: EnvConfig | None = None, weights_dir: str | Path | None = None,
                    device: str = "cpu", name: str = "pis-blbf") -> "LearnedOrderHeuristic":
        """π_s of ``dataset`` (``<checkpoint>-order``, else the shipped ``<dataset>-order``) with ``heuristic``.

        Args:
            dataset: the prepared dataset it acts on.
            heuristic: registry id of the placing heuristic (``blbf``: the resolution-complete set).
            checkpoint: a placement checkpoint stem whose ``-order`` pair holds π_s; None = shipped.
            env_config: the environment; None = the dataset's own.
            weights_dir: where shipped weights live (default :data:`WEIGHTS_DIR`).
            device: torch device of π_s.
            name: method name.

        Raises:
            CheckpointError: K > 1 and no ordering weights (the message says how to train them).
            CheckpointMismatchError: they do not fit the environment.
        """
        from packbench.registry import methods

        if env_config is None:
            from packbench.env.factory import env_config_for

            env_config = env_config_for(dataset)
        order = None
        if env_config.buffer_size > 1:
            root = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
            stem = Path(checkpoint) if checkpoint is not None else root / dataset.name
            order = learned_order_for(stem, env_config, name, dataset.name, device)
        return cls(methods.make(heuristic, dataset=dataset), order, name)

    @property
    def loads_weights(self) -> bool:
        """Whether a checkpoint is read: only with a buffer (K > 1), where π_s picks the object."""
        return self.order is not None

    def reset(self, seed: int | None = None) -> None:
        """Start an episode (the heuristic's; π_s is deterministic)."""
        self.placement.reset(seed)

    def select(self, obs: Observation) -> tuple[int, int]:
        """``(slot, row)``: π_s's slot (0 when K = 1) and the heuristic's row of it."""
        return self.placement.select(obs)

    def weights_identity(self) -> str:
        """A short hash of π_s's weights ("" with K = 1, where the method is its heuristic)."""
        import hashlib

        sha = _order_sha(self.order)
        return hashlib.sha256(sha.encode()).hexdigest()[:16] if sha else ""

    def describe(self) -> dict:
        """Where π_s's weights came from (for run records)."""
        return {"order_checkpoint": str(self.order.source) if self.order is not None and self.order.source else None}
