"""The candidate-Q network of the placement policy (docs/method/policies.md).

CNN + PointNet + candidate MLP, with a dueling, distributional (C51), noisy head.

Inputs (one batch of observations, all ``float32`` unless noted)::

    heightmap  (B, nx, ny)  metres above the floor (any nx, ny)
    points     (B, P, 3)    canonical surface cloud of the incoming object, metres, FLB at 0
    candidates (B, N, 4)    rows (theta [rad], lx, ly, lz [m]); padding rows are zeros
    mask       (B, N) bool  True for real, valid candidates

Outputs: ``log_probs`` (B, N, atoms) over the return support ``linspace(v_min, v_max, atoms)``
and ``q`` (B, N) = expected return, ``-inf`` on masked rows.

Design decisions (why, not what):

* The dueling combination is taken over *valid* candidates only:
  ``logits_i = V + A_i - mean_{j valid} A_j``. Masked rows are zeroed at the input and their
  outputs replaced by a uniform distribution / ``-inf``, so nothing a padding row carries can
  leak into valid rows, the value stream, the argmax or a bootstrap target.
* Besides the raw ``(cos θ, sin θ, lx/Sx, ly/Sy, lz/Sz)``, each candidate gets cheap derived
  geometry: the rotated footprint ``(wx, wy)`` estimated from the cloud's AABB extents
  ``(ex, ey, ez)`` (exact for boxes), the far corner ``lx + wx``, ``ly + wy`` and the object's
  top after placement ``lz + ez`` — plus CNN features bilinearly sampled under the footprint
  centre. These local features give the per-candidate advantage a direct view of the gaps it
  would fill, which is what makes learning efficient on a CPU budget. They assume ``theta`` is
  the in-plane rotation applied to the canonical cloud; a wrong assumption only makes a
  feature less informative, never breaks masking or equivariance.
* ``footprint_features`` adds six exact statistics of the heightmap under and around each
  candidate's footprint (summed-area table; :meth:`CandidateQNet._footprint`). A centre sample
  of a stride-2 feature map sees a few cells, while a footprint spans up to the whole bin; the
  policies trained without them imitated their teacher (HM on candidates) ~1 point short on
  BlockOut. They are the cheap, exact form of what the heuristics score on, and they leave the
  advantage stream free to weigh them against everything else in the state.
* The heightmap CNN ends in an adaptive pool, so any map size works.
* Cost scales with the number of *valid* candidates: the padding tail is never computed and
  the per-candidate stream runs on the packed valid rows. Measured on one core of the 2-core
  dev machine (``torch.set_num_threads(1)``, default widths, 0.61 M parameters): batch-1,
  N = 500 inference 1.6 ms median with 50 valid rows, 2.1 ms with all 500 valid (limit 5 ms,
  asserted in ``tests/learned/test_networks.py``); a Rainbow update at batch 32 with ~150
  valid rows about 0.25-0.3 s, dominated by the PointNet over 32 x 1024 points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn
from torch.nn import functional as F

from packbench.learned.encoders import HeightmapCNN, PointNet, conv_stack, map_features, mlp
from packbench.types import Container

__all__ = ["NetConfig", "NoisyLinear", "PointNet", "HeightmapCNN", "CandidateQNet", "init_parameters",
           "normalise_net_config", "widen_state_dict"]


def normalise_net_config(cfg, point_layers: tuple[int, int]) -> None:
    """Normalise and check the fields a network config shares (a frozen dataclass, in place).

    JSON / YAML round trips give lists and dicts: the container becomes a :class:`Container`
    and the channel widths tuples, so equal configs compare equal. ``point_layers`` bounds the
    number of PointNet widths (min, max).

    Raises:
        ValueError: naming the config class, for 3 CNN widths missing, a PointNet width count
            outside ``point_layers``, ``v_max <= v_min`` or fewer than 2 atoms.
    """
    name = type(cfg).__name__
    if isinstance(cfg.container, dict):
        object.__setattr__(cfg, "container", Container(**cfg.container))
    elif not isinstance(cfg.container, Container):
        object.__setattr__(cfg, "container", Container.from_list(cfg.container))
    object.__setattr__(cfg, "cnn_channels", tuple(int(c) for c in cfg.cnn_channels))
    object.__setattr__(cfg, "point_channels", tuple(int(c) for c in cfg.point_channels))
    lo, hi = point_layers
    if len(cfg.cnn_channels) != 3 or not lo <= len(cfg.point_channels) <= hi:
        want = f"{lo}" if lo == hi else f"at least {lo}"
        raise ValueError(f"{name}: cnn_channels needs 3 widths and point_channels {want}, got "
                         f"{cfg.cnn_channels} and {cfg.point_channels}")
    if not cfg.v_max > cfg.v_min or cfg.atoms < 2:
        raise ValueError(f"{name}: need v_max > v_min and atoms >= 2, got "
                         f"[{cfg.v_min}, {cfg.v_max}] with {cfg.atoms} atoms")


@dataclass(frozen=True)
class NetConfig:
    """Architecture and input normalisation of :class:`CandidateQNet`.

    Attributes:
        container: the bin (metres); heights are divided by ``sz``, positions by ``sx, sy``.
        dh: heightmap cell size, metres (recorded so a checkpoint can be checked; the network
            itself accepts any map size).
        n_points: points per cloud P (the network accepts any P; recorded for checkpoints).
        n_candidates: candidate rows N (any N works; recorded for checkpoints).
        atoms: C51 support size.
        v_min / v_max: support bounds of the return distribution. Rewards are
            ``reward_scale * volume / volume(C)`` >= 0 and an episode's sum is at most
            ``reward_scale * utility`` (10 by default), so ``[0, 10]`` covers every return.
        cnn_channels: channels of the three 3x3 conv layers (strides 1, 2, 2).
        pool: the CNN output is adaptively average-pooled to ``pool x pool``.
        point_channels: widths of the PointNet shared MLP (max-pooled at the end).
        state_dim: width of the fused state feature ``s = MLP(f_h, f_p)``.
        cand_dim: width of the per-candidate feature ``f_a^i``.
        head_hidden: hidden width of the value and advantage streams (noisy layers).
        noisy_std: initial sigma scale of the factorised-Gaussian noisy layers (Fortunato 2018).
        local_features: sample CNN features under each candidate's footprint centre.
        footprint_features: exact heightmap statistics of each candidate's footprint (mean
            height under it, the gap to ``lz``, and the four neighbouring strips' heights
            relative to ``lz``, walls counting as ``sz``); see :meth:`CandidateQNet._footprint`.
            Checkpoints saved before this option existed record ``False``.
        seed: seed of parameter initialisation and of the noise generator.
    """

    container: Container = field(default_factory=Container)
    dh: float = 0.01
    n_points: int = 1024
    n_candidates: int = 500
    atoms: int = 51
    v_min: float = 0.0
    v_max: float = 10.0
    cnn_channels: tuple[int, int, int] = (32, 64, 64)
    pool: int = 4
    point_channels: tuple[int, int] = (64, 128)
    state_dim: int = 256
    cand_dim: int = 64
    head_hidden: int = 128
    noisy_std: float = 0.5
    local_features: bool = True
    footprint_features: bool = True
    seed: int = 0

    def __post_init__(self):
        normalise_net_config(self, point_layers=(2, 2))


    @classmethod
    def from_dict(cls, data: dict) -> "NetConfig":
        """Inverse of :func:`packbench.config.to_dict`; an unknown key is an error naming it."""
        from packbench.config import from_dict

        return from_dict(cls, data, "NetConfig")

    def support(self) -> torch.Tensor:
        """(atoms,) float32 return support ``linspace(v_min, v_max, atoms)``."""
        return torch.linspace(self.v_min, self.v_max, self.atoms)


class NoisyLinear(nn.Module):
    """Linear layer with factorised Gaussian parameter noise (Fortunato et al., 2018).

    ``y = (mu_w + sigma_w * eps_w) x + mu_b + sigma_b * eps_b`` with ``eps_w = f(eps_out)
    f(eps_in)^T``, ``f(x) = sign(x) sqrt(|x|)``. In ``eval()`` mode the noise is off (mean
    weights only), which is the greedy policy used for evaluation.
    """

    def __init__(self, in_features: int, out_features: int, std_init: float = 0.5, bias: bool = True):
        super().__init__()
        self.in_features, self.out_features, self.std_init = in_features, out_features, std_init
        self.weight_mu = nn.Parameter(torch.empty(out_features, in_features))
        self.weight_sigma = nn.Parameter(torch.empty(out_features, in_features))
        self.register_buffer("eps_in", torch.zeros(in_features))
        self.register_buffer("eps_out", torch.zeros(out_features))
        if bias:
            self.bias_mu = nn.Parameter(torch.empty(out_features))
            self.bias_sigma = nn.Parameter(torch.empty(out_features))
        else:
            self.register_parameter("bias_mu", None)
            self.register_parameter("bias_sigma", None)

    def reset_parameters(self, gen: torch.Generator | None = None) -> None:
        """Initialise mu ~ U(±1/sqrt(in)) and sigma = std_init / sqrt(in) (the paper's choice)."""
        bound = 1.0 / math.sqrt(self.in_features)
        with torch.no_grad():
            self.weight_mu.uniform_(-bound, bound, generator=gen)
            self.weight_sigma.fill_(self.std_init * bound)
            if self.bias_mu is not None:
                self.bias_mu.uniform_(-bound, bound, generator=gen)
                self.bias_sigma.fill_(self.std_init / math.sqrt(self.out_features))

    @staticmethod
    def _f(x: torch.Tensor) -> torch.Tensor:
        return x.sign() * x.abs().sqrt()

    def reset_noise(self, gen: torch.Generator | None = None) -> None:
        """Draw fresh factorised noise from ``gen`` (an explicit generator; never global RNG)."""
        with torch.no_grad():
            self.eps_in.copy_(self._f(torch.randn(self.in_features, generator=gen)))
            self.eps_out.copy_(self._f(torch.randn(self.out_features, generator=gen)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., in) -> (..., out); the mean weights in eval mode, the noisy ones in train mode.

        The noise is the one last drawn by :meth:`reset_noise`, so repeated calls between two
        draws use the same noisy weights.
        """
        if not self.training:
            return F.linear(x, self.weight_mu, self.bias_mu)
        # Materialise the noisy (out, in) weight once: it is far smaller than the per-candidate
        # activations (M rows), so one matmul beats the two of the "noise on x" form.
        weight = self.weight_mu + self.weight_sigma * torch.outer(self.eps_out, self.eps_in)
        bias = None if self.bias_mu is None else self.bias_mu + self.bias_sigma * self.eps_out
        return F.linear(x, weight, bias)


def init_parameters(module: nn.Module, gen: torch.Generator) -> None:
    """Re-initialise every conv/linear/noisy layer of ``module`` from the explicit ``gen``.

    Conv and linear layers get PyTorch's default (Kaiming-uniform with a = sqrt(5)) scheme, so
    results match stock init but are reproducible without touching the global RNG.
    """
    for m in module.modules():
        if isinstance(m, NoisyLinear):
            m.reset_parameters(gen)
            m.reset_noise(gen)
        elif isinstance(m, (nn.Linear, nn.Conv2d)):
            fan_in = nn.init._calculate_correct_fan(m.weight, "fan_in")
            bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
            with torch.no_grad():
                # kaiming_uniform(a=sqrt(5)) reduces to U(±1/sqrt(fan_in)), as is the bias.
                m.weight.uniform_(-bound, bound, generator=gen)
                if m.bias is not None:
                    m.bias.uniform_(-bound, bound, generator=gen)


N_GEOM = 10  # per-candidate input features, see CandidateQNet._candidate_features
N_FOOT = 6  # per-candidate footprint statistics, see CandidateQNet._footprint


class CandidateQNet(nn.Module):
    """Q(s, a_i) = V(f_h, f_p) + A(f_h, f_p, f_a^i) as a C51 distribution per candidate."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        # torch's layer constructors draw their default init from the global RNG; fork it so
        # building a network never changes global state (all weights are then re-drawn from
        # the explicit, seeded generator).
        with torch.random.fork_rng(devices=[]):
            self._build(cfg)
        self.register_buffer("support", cfg.support())
        self.register_buffer("scale", torch.tensor(cfg.container.size, dtype=torch.float32))
        self.noise_gen = torch.Generator().manual_seed(int(cfg.seed))
        init_parameters(self, self.noise_gen)

    def _build(self, cfg: NetConfig) -> None:
        _, c2, c3 = cfg.cnn_channels
        # The encoder layers stay direct attributes (not a HeightmapCNN child): the shipped
        # checkpoints name them conv1..conv3, map_fc.
        self.conv1, self.conv2, self.conv3 = conv_stack(cfg.cnn_channels)
        self.map_fc = nn.Linear(c3 * cfg.pool * cfg.pool, cfg.state_dim)
        self.pointnet = PointNet(cfg.point_channels)
        self.state_fc = mlp([cfg.state_dim + self.pointnet.out_dim, cfg.state_dim])
        extra = (c2 if cfg.local_features else 0) + (N_FOOT if cfg.footprint_features else 0)
        # Input order: geometry, local CNN features, footprint statistics (appended last so a
        # checkpoint without them can be widened with zero columns, see :func:`widen_state_dict`).
        self.cand_mlp = mlp([N_GEOM + extra, cfg.cand_dim, cfg.cand_dim])
        h, std = cfg.head_hidden, cfg.noisy_std
        self.value1 = NoisyLinear(cfg.state_dim, h, std)
        self.value2 = NoisyLinear(h, cfg.atoms, std)
        # The advantage's first layer acts on concat(s, f_a^i); it is split into a state part
        # (computed once per state) and a candidate part so the N-fold work stays small.
        self.adv1_state = NoisyLinear(cfg.state_dim, h, std)
        self.adv1_cand = NoisyLinear(cfg.cand_dim, h, std, bias=False)
        self.adv2 = NoisyLinear(h, cfg.atoms, std)

    # ------------------------------------------------------------------ noise
    def reset_noise(self) -> None:
        """Resample the noise of every noisy layer (call once per acting/learning step)."""
        for m in self.modules():
            if isinstance(m, NoisyLinear):
                m.reset_noise(self.noise_gen)

    # ------------------------------------------------------------------ encoders
    def _encode_map(self, heightmap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, nx, ny) metres -> f_h (B, state_dim) and the stride-2 feature map."""
        return map_features(heightmap / self.scale[2], (self.conv1, self.conv2, self.conv3), self.map_fc,
                             self.cfg.pool)

    def _encode_points(self, points: torch.Tensor) -> torch.Tensor:
        """(B, P, 3) metres -> f_p (B, p2): shared MLP then max pool (PointNet)."""
        return self.pointnet(points / self.scale)

    def _candidate_features(self, cand: torch.Tensor, extents: torch.Tensor) -> torch.Tensor:
        """(B, N, 4) rows + (B, 3) object extents -> (B, N, N_GEOM) normalised geometry."""
        sx, sy, sz = self.scale
        theta, lx, ly, lz = cand.unbind(-1)
        c, s = torch.cos(theta), torch.sin(theta)
        ex, ey, ez = (e.unsqueeze(1) for e in extents.unbind(-1))
        wx = c.abs() * ex + s.abs() * ey  # rotated AABB footprint (exact for boxes)
        wy = s.abs() * ex + c.abs() * ey
        feats = [c, s, lx / sx, ly / sy, lz / sz, wx / sx, wy / sy, (lx + wx) / sx, (ly + wy) / sy,
                 (lz + ez) / sz]
        return torch.stack(feats, dim=-1)

    def _local(self, fmap: torch.Tensor, geom: torch.Tensor) -> torch.Tensor:
        """Bilinear samples of ``fmap`` (B, C, h, w) at the footprint centres -> (B, N, C)."""
        cx = geom[..., 2] + 0.5 * geom[..., 5]  # (lx + wx/2) / Sx in [0, 1]
        cy = geom[..., 3] + 0.5 * geom[..., 6]
        # grid_sample's last coordinate indexes width (the map's y axis), the first height (x);
        # with align_corners=False, -1 and +1 are the outer edges of the border cells.
        grid = torch.stack([2.0 * cy - 1.0, 2.0 * cx - 1.0], dim=-1).unsqueeze(2)
        out = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="border", align_corners=False)
        return out.squeeze(3).transpose(1, 2)

    def _footprint(self, heightmap: torch.Tensor, geom: torch.Tensor) -> torch.Tensor:
        """(B, nx, ny) metres + (B, N, N_GEOM) geometry -> (B, N, N_FOOT) footprint statistics.

        The footprint is the candidate's rotated AABB ``[lx, lx + wx] x [ly, ly + wy]`` snapped to
        cells. Features, all divided by ``sz`` and clipped to [-1, 1]: the mean container height
        under it, ``lz`` minus that mean (the empty space the placement would leave below the
        object's AABB bottom), and for each of the four one-cell strips next to it (-x, +x, -y,
        +y) the strip's mean height minus ``lz`` (positive: a neighbour or wall to lean on; the
        wall outside the bin counts as ``sz``). Exact rectangle sums via a summed-area table, so
        the cost is four gathers per rectangle. These are the quantities the heuristics score
        on (HM's height increase is ``area * (lz + ez - mean)`` for a box), handed to the
        advantage stream instead of being left for a CPU-budget run to rediscover.
        """
        b, nx, ny = heightmap.shape
        sz = self.scale[2]
        sat = F.pad(heightmap.cumsum(1).cumsum(2), (1, 0, 1, 0)).reshape(b, -1)  # (B, (nx+1)(ny+1))
        i0 = (geom[..., 2] * nx).round().clamp(0, nx - 1).long()
        j0 = (geom[..., 3] * ny).round().clamp(0, ny - 1).long()
        i1 = torch.maximum((geom[..., 7] * nx).round().long().clamp(max=nx), i0 + 1)
        j1 = torch.maximum((geom[..., 8] * ny).round().long().clamp(max=ny), j0 + 1)

        def mean(a0, a1, c0, c1):
            """Mean height over cells [a0, a1) x [c0, c1), bounds clamped into the map.

            An empty rectangle, i.e. beyond a wall, gives the wall height sz.
            """
            a0, a1, c0, c1 = a0.clamp(0, nx), a1.clamp(0, nx), c0.clamp(0, ny), c1.clamp(0, ny)
            g = lambda i, j: sat.gather(1, i * (ny + 1) + j)  # noqa: E731
            total = g(a1, c1) - g(a0, c1) - g(a1, c0) + g(a0, c0)
            area = ((a1 - a0) * (c1 - c0)).to(total.dtype)
            return torch.where(area > 0, total / area.clamp(min=1), sz.to(total.dtype))

        lz = geom[..., 4] * sz
        under = mean(i0, i1, j0, j1)
        sides = [mean(i0 - 1, i0, j0, j1), mean(i1, i1 + 1, j0, j1), mean(i0, i1, j0 - 1, j0), mean(i0, i1, j1, j1 + 1)]
        feats = [under, lz - under] + [side - lz for side in sides]
        return (torch.stack(feats, dim=-1) / sz).clamp(-1.0, 1.0)

    # ------------------------------------------------------------------ forward
    def forward(
        self, heightmap: torch.Tensor, points: torch.Tensor, candidates: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Return distribution and expectation over candidates.

        Args:
            heightmap: (B, nx, ny) float32, metres.
            points: (B, P, 3) float32, metres, canonical frame.
            candidates: (B, N, 4) float32 rows (theta rad, lx, ly, lz metres).
            mask: (B, N) bool, True for valid candidates.

        Returns:
            log_probs: (B, N, atoms) log-probabilities over ``self.support``; masked rows are
                uniform (they carry no information).
            q: (B, N) expected return, ``-inf`` on masked rows.
        """
        mask = mask.bool()
        b, n = mask.shape
        # Rows after the last valid one (the padding tail) are never computed; inside the kept
        # range, padded rows are zeroed so huge or non-finite values cannot reach any
        # computation (not even as NaN * 0 in a gradient).
        used = mask.any(dim=0).nonzero()
        n_used = int(used.max()) + 1 if used.numel() else 0
        kept = mask[:, :n_used]
        cand = torch.where(kept.unsqueeze(-1), candidates[:, :n_used], torch.zeros((), dtype=candidates.dtype))
        f_h, fmap = self._encode_map(heightmap)
        state = self.state_fc(torch.cat([f_h, self._encode_points(points)], dim=1))
        geom = self._candidate_features(cand, points.amax(dim=1) - points.amin(dim=1))
        if self.cfg.local_features:
            geom = torch.cat([geom, self._local(fmap, geom)], dim=-1)
        if self.cfg.footprint_features:
            geom = torch.cat([geom, self._footprint(heightmap, geom)], dim=-1)
        # The per-candidate stream runs on the valid rows only, packed as (M, ·): padding
        # (most of N = 500 in practice) costs nothing, and cannot influence anything.
        bi, ni = kept.nonzero(as_tuple=True)
        f_a = self.cand_mlp(geom[bi, ni])
        value = self.value2(F.relu(self.value1(state)))  # (B, atoms)
        adv = self.adv2(F.relu(self.adv1_state(state)[bi] + self.adv1_cand(f_a)))  # (M, atoms)
        # Dueling combination with the advantage mean over VALID candidates of each state.
        n_valid = mask.sum(dim=1).clamp(min=1).unsqueeze(1).to(adv.dtype)
        adv_mean = torch.zeros_like(value).index_add(0, bi, adv) / n_valid
        log_p_valid = F.log_softmax(value[bi] + adv - adv_mean[bi], dim=-1)
        atoms = self.cfg.atoms
        log_probs = torch.full((b, n, atoms), -math.log(atoms), dtype=adv.dtype, device=adv.device)
        log_probs = log_probs.index_put((bi, ni), log_p_valid)
        q = torch.full((b, n), float("-inf"), dtype=adv.dtype, device=adv.device)
        q = q.index_put((bi, ni), (log_p_valid.exp() * self.support).sum(-1))
        return log_probs, q


def widen_state_dict(state: dict, net: nn.Module) -> dict:
    """``state`` (a :class:`CandidateQNet` state dict) fitted to a ``net`` with more per-candidate inputs.

    The extra input columns of its first candidate layer are zero, so the widened network
    computes exactly what the saved one did until training uses them.

    Only trailing input columns of ``cand_mlp.0.weight`` may differ (the footprint statistics
    are appended last); any other shape difference is left for ``load_state_dict`` to report.
    """
    out = dict(state)
    key = "cand_mlp.0.weight"
    mine = net.state_dict()[key]
    old = out.get(key)
    if old is not None and old.shape[0] == mine.shape[0] and old.shape[1] < mine.shape[1]:
        wide = torch.zeros_like(mine)
        wide[:, : old.shape[1]] = old
        out[key] = wide
    return out
