"""The learned ordering policy π_s of the buffered problem (docs/method/policies.md#ordering-policy).

With a buffer of K objects, π_s picks which one to pack next; the placement policy π then
places it. The network, :class:`OrderQNet`, reads:

    heightmap  (B, nx, ny)      metres above the floor (any nx, ny)
    points     (B, K, P, 3)     canonical surface cloud of each buffered object, metres, FLB at 0
    mask       (B, K) bool      True for a buffered object that has at least one valid candidate

and returns ``log_probs`` (B, K, atoms) over the support ``linspace(v_min, v_max, atoms)`` (the
placement network's C51 layout, so both learn with one Rainbow update) and ``q`` (B, K), the
expected return, ``-inf`` on masked slots.

Architecture: each object's cloud through the placement policy's :class:`PointNet` -> f_p^k;
the heightmap through the same :class:`HeightmapCNN` family -> f_h; node k = MLP(f_p^k, f_h);
``gat_layers`` layers of multi-head attention over the K nodes (a fully connected graph whose
edges are learned attention weights: a graph attention network), each with a residual
connection and a residual feed-forward step -> f_g^k; a dueling, distributional, noisy head
whose state feature is the mean of f_g over the live slots.

Design decisions (why, not what):

* Masked slots (empty, or holding an object without any valid candidate) are zeroed at the
  input, never attended to, left out of the mean and the advantage mean, and get a uniform
  distribution and Q = -inf: a masked slot can neither win nor change a live slot's Q.
* No positional encoding and only symmetric pooling: permuting the K objects permutes the Q
  values (the arrival order is not an input; ties go to the earlier slot at selection only).
* The network accepts any K: a policy trained with K = 10 is evaluated at K = 3 and 5 as the
  method does, and during training the buffer holds fewer objects once a sequence runs out.
  Loading refuses a K above the one trained with (:func:`load_order_net`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from packbench.baselines.base import OrderPolicy
from packbench.learned.encoders import HeightmapCNN, PointNet, mlp
from packbench.learned.networks import NoisyLinear, init_parameters, normalise_net_config
from packbench.types import Container, Observation

__all__ = ["OrderNetConfig", "GraphAttention", "OrderQNet", "LearnedOrder", "order_inputs", "order_weights_path",
           "order_config", "load_order_net", "ORDER_SUFFIX"]

#: the ordering weights of placement checkpoint ``X`` are the checkpoint ``X-order``
ORDER_SUFFIX = "-order"


@dataclass(frozen=True)
class OrderNetConfig:
    """Architecture and input normalisation of :class:`OrderQNet`.

    Attributes:
        container: the bin (metres); heights are divided by ``sz``, points by ``sx, sy, sz``.
        dh: heightmap cell size, metres (recorded so a checkpoint can be checked; the network
            itself accepts any map size).
        n_points: points per cloud P (the network accepts any P; recorded for checkpoints).
        buffer_size: K the policy is trained with; it acts on any buffer of at most K objects.
        atoms: C51 support size (the placement network's, so one Rainbow update serves both).
        v_min / v_max: support bounds of the return distribution, as the placement network's.
        cnn_channels: channels of the heightmap CNN's three 3x3 conv layers (strides 1, 2, 2).
        pool: the CNN output is adaptively average-pooled to ``pool x pool``.
        map_dim: width of the heightmap feature f_h.
        point_channels: widths of the PointNet shared MLP (max-pooled at the end) -> f_p^k.
        node_dim: width of the graph nodes and of f_g^k.
        heads: attention heads per layer (must divide ``node_dim``).
        gat_layers: graph attention layers.
        head_hidden: hidden width of the value and advantage streams (noisy layers).
        noisy_std: initial sigma scale of the factorised-Gaussian noisy layers (Fortunato 2018).
        seed: seed of parameter initialisation and of the noise generator.
    """

    container: Container = field(default_factory=Container)
    dh: float = 0.01
    n_points: int = 1024
    buffer_size: int = 10
    atoms: int = 51
    v_min: float = 0.0
    v_max: float = 10.0
    cnn_channels: tuple[int, int, int] = (32, 64, 64)
    pool: int = 4
    map_dim: int = 128
    point_channels: tuple[int, int] = (64, 128)
    node_dim: int = 128
    heads: int = 4
    gat_layers: int = 2
    head_hidden: int = 128
    noisy_std: float = 0.5
    seed: int = 0

    def __post_init__(self):
        normalise_net_config(self, point_layers=(1, 1 << 30))
        if self.heads < 1 or self.node_dim % self.heads or self.gat_layers < 1 or self.buffer_size < 1:
            raise ValueError(f"OrderNetConfig: need heads dividing node_dim, gat_layers >= 1 and buffer_size >= 1, "
                             f"got heads {self.heads}, node_dim {self.node_dim}, gat_layers {self.gat_layers}, "
                             f"buffer_size {self.buffer_size}")

    @classmethod
    def from_dict(cls, data: dict) -> "OrderNetConfig":
        """Inverse of :func:`packbench.config.to_dict`; an unknown key is an error naming it."""
        from packbench.config import from_dict

        return from_dict(cls, data, "OrderNetConfig")

    def support(self) -> torch.Tensor:
        """(atoms,) float32 return support ``linspace(v_min, v_max, atoms)``."""
        return torch.linspace(self.v_min, self.v_max, self.atoms)


class GraphAttention(nn.Module):
    """One graph attention layer over the buffer: multi-head dot-product attention, residual.

    ``x <- x + Attn(LN(x))`` over the nodes a node may attend to, then ``x <- x + FF(LN(x))``
    (pre-norm, as in transformer encoders: stable from the first update on).

    Args:
        dim: node width.
        heads: attention heads (divide ``dim``).
    """

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(inplace=True), nn.Linear(2 * dim, dim))

    def forward(self, x: torch.Tensor, attend: torch.Tensor) -> torch.Tensor:
        """(B, K, dim) nodes, (B, K) bool keys to attend to (at least one per row) -> (B, K, dim)."""
        b, k, d = x.shape
        q, key, v = self.qkv(self.norm1(x)).view(b, k, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        h = F.scaled_dot_product_attention(q, key, v, attn_mask=attend[:, None, None, :])
        x = x + self.out(h.transpose(1, 2).reshape(b, k, d))
        return x + self.ff(self.norm2(x))


class OrderQNet(nn.Module):
    """Q(s, k) over the K buffered objects as a C51 distribution per slot (see the module docstring)."""

    def __init__(self, cfg: OrderNetConfig):
        super().__init__()
        self.cfg = cfg
        # Layer constructors draw default init from the global RNG: fork it, then re-draw
        # every weight from the explicit, seeded generator (as CandidateQNet does).
        with torch.random.fork_rng(devices=[]):
            self.cnn = HeightmapCNN(cfg.cnn_channels, cfg.pool, cfg.map_dim)
            self.pointnet = PointNet(cfg.point_channels)
            self.node_fc = mlp([self.pointnet.out_dim + cfg.map_dim, cfg.node_dim])
            self.gat = nn.ModuleList(GraphAttention(cfg.node_dim, cfg.heads) for _ in range(cfg.gat_layers))
            h, std = cfg.head_hidden, cfg.noisy_std
            self.value1 = NoisyLinear(cfg.node_dim, h, std)
            self.value2 = NoisyLinear(h, cfg.atoms, std)
            # the advantage's first layer on concat(s, f_g^k), split into a state and a node part
            self.adv1_state = NoisyLinear(cfg.node_dim, h, std)
            self.adv1_node = NoisyLinear(cfg.node_dim, h, std, bias=False)
            self.adv2 = NoisyLinear(h, cfg.atoms, std)
        self.register_buffer("support", cfg.support())
        self.register_buffer("scale", torch.tensor(cfg.container.size, dtype=torch.float32))
        self.noise_gen = torch.Generator().manual_seed(int(cfg.seed))
        init_parameters(self, self.noise_gen)

    def reset_noise(self) -> None:
        """Resample the noise of every noisy layer (call once per acting/learning step)."""
        for m in self.modules():
            if isinstance(m, NoisyLinear):
                m.reset_noise(self.noise_gen)

    def forward(self, heightmap: torch.Tensor, points: torch.Tensor,
                mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return distribution and expectation over the buffer slots.

        Args:
            heightmap: (B, nx, ny) float32, metres.
            points: (B, K, P, 3) float32, metres, each cloud in its canonical frame.
            mask: (B, K) bool, True for a slot whose object can be placed.

        Returns:
            log_probs: (B, K, atoms) log-probabilities over ``self.support``; masked slots uniform.
            q: (B, K) expected return, ``-inf`` on masked slots.
        """
        mask = mask.bool()
        b, k = mask.shape
        # zeroed, so nothing a masked slot holds (padding, NaN) reaches any computation
        pts = torch.where(mask[:, :, None, None], points, torch.zeros((), dtype=points.dtype))
        f_h = self.cnn(heightmap / self.scale[2])
        f_p = self.pointnet(pts / self.scale)
        x = self.node_fc(torch.cat([f_p, f_h[:, None].expand(b, k, -1)], dim=-1))
        # a state without any live slot attends to all (its outputs are masked below)
        attend = mask | ~mask.any(dim=1, keepdim=True)
        for layer in self.gat:
            x = layer(x, attend)
        w = (mask.to(x.dtype) / mask.sum(dim=1, keepdim=True).clamp(min=1).to(x.dtype)).unsqueeze(-1)
        state = (x * w).sum(dim=1)  # mean of f_g over the live slots
        value = self.value2(F.relu(self.value1(state)))  # (B, atoms)
        adv = self.adv2(F.relu(self.adv1_state(state)[:, None] + self.adv1_node(x)))  # (B, K, atoms)
        adv_mean = (adv * w).sum(dim=1, keepdim=True)  # over live slots only
        log_p = F.log_softmax(value[:, None] + adv - adv_mean, dim=-1)
        uniform = torch.full((), -math.log(self.cfg.atoms), dtype=log_p.dtype, device=log_p.device)
        log_p = torch.where(mask[..., None], log_p, uniform)
        q = (log_p.exp() * self.support).sum(-1)
        return log_p, torch.where(mask, q, torch.full((), float("-inf"), dtype=q.dtype, device=q.device))


def order_inputs(obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One decision as π_s's inputs (also what a replay row of π_s holds).

    Returns:
        ``heightmap`` (nx, ny) float32 metres, ``points`` (K, P, 3) float32 metres and ``mask``
        (K,) bool (True where the slot's candidate set has a valid row), K = the slots of ``obs``.

    Raises:
        ValueError: ``obs`` carries no point clouds (the acting method must ask for points).
    """
    sets = obs.candidates_per_item
    if len(obs.points_per_item) != len(sets):
        raise ValueError(f"π_s needs each buffered object's point cloud; the observation has "
                         f"{len(obs.points_per_item)} for {len(sets)} slots (the method must set needs_points = True)")
    mask = np.array([c.mask.any() for c in sets], dtype=bool)
    points = np.stack([np.asarray(p, dtype=np.float32) for p in obs.points_per_item])
    return np.asarray(obs.heightmap, dtype=np.float32), points, mask


class LearnedOrder(OrderPolicy):
    """π_s as an :class:`~packbench.baselines.base.OrderPolicy`: the slot of highest Q.

    Greedy (noise off), deterministic; ties go to the earlier slot. With no placeable object
    it returns slot 0 (the episode then ends, as for every ordering rule).

    Args:
        net: the ordering network (moved to nothing: it stays on its device).
        source: the checkpoint it was loaded from (None for an in-memory network).
        weights_sha256: SHA-256 of the loaded weights file (identifies the weights in run folders).
    """

    name = "pi_s"

    def __init__(self, net: OrderQNet, source: Path | None = None, weights_sha256: str | None = None):
        self.net, self.source, self.weights_sha256 = net, source, weights_sha256

    def q_values(self, obs: Observation) -> np.ndarray:
        """(K,) float Q of each buffer slot, ``-inf`` where the object cannot be placed."""
        heightmap, points, mask = order_inputs(obs)
        dev = next(self.net.parameters()).device
        args = [torch.from_numpy(a[None]).to(dev) for a in (heightmap, points, mask)]
        was_training = self.net.training
        self.net.eval()
        try:
            with torch.no_grad():
                return self.net(*args)[1][0].cpu().numpy()
        finally:
            self.net.train(was_training)

    def choose(self, obs: Observation) -> int:
        """The buffer slot of highest Q among the objects that can be placed."""
        if not any(c.mask.any() for c in obs.candidates_per_item):
            return 0
        return int(np.argmax(self.q_values(obs)))  # the first maximum: the earlier slot


def order_weights_path(placement: str | os.PathLike) -> Path:
    """The ordering checkpoint stem of placement checkpoint ``placement``: ``<stem>-order``.

    A given ``.pt`` / ``.json`` suffix is stripped first (``weights/blockout.pt`` ->
    ``weights/blockout-order``).
    """
    path = Path(placement)
    if path.suffix in (".pt", ".json"):
        path = path.with_suffix("")
    return path.with_name(path.name + ORDER_SUFFIX)


def order_config(placement_config: dict, net_cfg: OrderNetConfig) -> dict:
    """The config saved with ordering weights.

    Args:
        placement_config: what placement weights record about the environment,
            :func:`packbench.learned.policy.policy_config` without ``net`` (container, Δh, Δθ
            and rotations, N, P, dataset schema version).
        net_cfg: the ordering network (its ``buffer_size`` is the K trained with).

    Returns:
        ``{**placement_config, "buffer_size": K, "net": {...}}``.
    """
    from packbench.config import to_dict

    base = {k: v for k, v in placement_config.items() if k != "net"}
    return {**base, "buffer_size": int(net_cfg.buffer_size), "net": to_dict(net_cfg)}


def load_order_net(path: str | os.PathLike, expected: dict, buffer_size: int,
                   map_location: str = "cpu") -> tuple[OrderQNet, dict]:
    """Load ordering weights for a buffer of ``buffer_size`` objects, config-checked.

    Args:
        path: the ordering checkpoint stem (or either file).
        expected: the environment's placement config (:func:`~packbench.learned.policy.policy_config`);
            every key must match the saved one.
        buffer_size: K of the environment; the saved (trained) K must be at least this.
        map_location: torch device.

    Returns:
        ``(network in eval mode, checkpoint metadata)``.

    Raises:
        CheckpointMismatchError: naming each differing key with both values (env keys, the
            dataset schema, ``buffer_size``).
        CheckpointError: files missing, unreadable, or weights that do not fit the recorded network.
    """
    from packbench.learned.checkpoint import (
        CheckpointError,
        CheckpointMismatchError,
        checkpoint_paths,
        config_differences,
        load_checkpoint,
        read_checkpoint_meta,
    )

    _, json_path = checkpoint_paths(path)
    meta = read_checkpoint_meta(path)
    saved = meta.get("config", {})
    diffs = [f"{k}: saved {s!r}, expected {e!r}" for k, s, e in config_differences(saved, expected)]
    trained_k = saved.get("buffer_size")
    if not isinstance(trained_k, int) or trained_k < buffer_size:
        diffs.append(f"buffer_size: saved {trained_k!r}, expected >= {buffer_size} (π_s acts on buffers of at most "
                     "the K it was trained with)")
    if diffs:
        raise CheckpointMismatchError(f"{json_path}: saved config does not match the environment "
                                      f"({len(diffs)} key(s)): {'; '.join(diffs)}")
    if "net" not in saved:
        raise CheckpointError(f"{json_path}: ordering checkpoint config lacks the network description 'net'")
    state, _ = load_checkpoint(path, map_location=map_location)
    net = OrderQNet(OrderNetConfig.from_dict(saved["net"])).to(map_location)
    try:
        net.load_state_dict(state["online"] if "online" in state else state)
    except RuntimeError as exc:
        first = str(exc).splitlines()[1].strip() if "\n" in str(exc) else str(exc)
        raise CheckpointError(f"{json_path}: the weights do not fit the network its 'net' records ({first})") from None
    return net.eval(), meta
