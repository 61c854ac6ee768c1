"""Rainbow learner for the candidate-Q placement policy (docs/method/policies.md; Hessel et al., 2018).

All six components: double Q, prioritised replay (importance weights, see
:mod:`packbench.learned.replay`), n-step returns (computed in the replay), dueling and
distributional C51 heads and noisy nets (:mod:`packbench.learned.networks`). The update in
:meth:`Learner.update` reads top to bottom in the paper's order, after CleanRL's
``rainbow_atari.py``.

Unlike the reference code, the next-state argmax runs over **valid** candidates only: padding
rows are never bootstrapped from, and a terminal transition or a next state without any valid
candidate bootstraps 0.

The learner knows nothing about processes: actors call :meth:`Learner.act` (or a copy of the
online network loaded from :meth:`Learner.policy_state_dict`), the learner loop calls
:meth:`Learner.train_step` (or :meth:`Learner.update` on a batch it sampled itself).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import torch

from packbench.config import to_dict
from packbench.learned.networks import CandidateQNet, NetConfig
from packbench.learned.replay import ReplayBuffer, TransitionBatch, linear_beta

__all__ = ["RainbowConfig", "Learner", "project_distribution"]


@dataclass(frozen=True)
class RainbowConfig:
    """Learner hyper-parameters.

    Attributes:
        gamma: discount γ (the method's 0.99).
        n_step: return horizon n (the replay must be built with the same n and γ).
        batch_size: transitions per update.
        lr: Adam learning rate (Rainbow: 6.25e-5; up to 1e-4 is fine here).
        adam_eps: Adam ε (Rainbow: 1.5e-4).
        grad_clip: max global gradient L2 norm.
        target_update: hard-copy the online weights to the target every this many updates
            (used when ``tau == 1``).
        tau: soft target update ``θ' <- τ θ + (1 - τ) θ'`` after every update when < 1.
        alpha: replay priority exponent α.
        beta0: initial importance-sampling exponent, annealed linearly to 1 ...
        beta_steps: ... over this many updates.
        priority_eps: added to |priority|.
    """

    gamma: float = 0.99
    n_step: int = 3
    batch_size: int = 32
    lr: float = 6.25e-5
    adam_eps: float = 1.5e-4
    grad_clip: float = 10.0
    target_update: int = 2000
    tau: float = 1.0
    alpha: float = 0.5
    beta0: float = 0.4
    beta_steps: int = 100_000
    priority_eps: float = 1e-6

    def make_replay(self, capacity: int, net: NetConfig, map_shape: tuple[int, int], **kwargs: Any) -> ReplayBuffer:
        """A :class:`ReplayBuffer` consistent with this config (n, γ, α) and ``net`` (N, P)."""
        return ReplayBuffer(capacity, map_shape, net.n_candidates, net.n_points, n_step=self.n_step,
                            gamma=self.gamma, alpha=self.alpha, priority_eps=self.priority_eps, **kwargs)


def project_distribution(next_probs: torch.Tensor, rewards: torch.Tensor, gamma_n: torch.Tensor,
                         terminal: torch.Tensor, support: torch.Tensor) -> torch.Tensor:
    """Categorical (C51) projection of ``r + γ^n z`` onto the fixed support.

    Args:
        next_probs: (B, atoms) probabilities of the bootstrap distribution.
        rewards: (B,) n-step returns.
        gamma_n: (B,) γ^m.
        terminal: (B,) bool; True bootstraps 0 (all mass goes to the projection of ``r``).
        support: (atoms,) evenly spaced atoms ``z``.

    Returns:
        (B, atoms) projected probabilities (rows sum to the rows of ``next_probs``).
    """
    atoms = support.numel()
    v_min, v_max = float(support[0]), float(support[-1])
    delta = (v_max - v_min) / (atoms - 1)
    discount = (gamma_n * (~terminal).to(gamma_n.dtype)).unsqueeze(1)
    tz = (rewards.unsqueeze(1) + discount * support.unsqueeze(0)).clamp(v_min, v_max)
    b = ((tz - v_min) / delta).clamp(0, atoms - 1)
    lower, upper = b.floor().long(), b.ceil().long()
    # A target landing exactly on an atom has lower == upper; (l == u) keeps its mass.
    w_lower = upper.to(b.dtype) + (lower == upper).to(b.dtype) - b
    w_upper = b - lower.to(b.dtype)
    out = torch.zeros_like(next_probs)
    out.scatter_add_(1, lower, next_probs * w_lower)
    out.scatter_add_(1, upper, next_probs * w_upper)
    return out


def _field(obs: Any, name: str) -> Any:
    return obs[name] if isinstance(obs, Mapping) else getattr(obs, name)


class Learner:
    """Online and target :class:`CandidateQNet`, Adam, and the Rainbow update.

    Args:
        net_cfg: network architecture (its ``seed`` seeds the online net; the target net's
            noise uses ``seed + 1``).
        cfg: learner hyper-parameters.
        device: torch device (``"cpu"`` here).
    """

    def __init__(self, net_cfg: NetConfig, cfg: RainbowConfig = RainbowConfig(), device: str = "cpu"):
        self.net_cfg, self.cfg, self.device = net_cfg, cfg, torch.device(device)
        self.online = CandidateQNet(net_cfg).to(self.device)
        self.target = CandidateQNet(dataclasses.replace(net_cfg, seed=net_cfg.seed + 1)).to(self.device)
        self.target.load_state_dict(self.online.state_dict())
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.lr, eps=cfg.adam_eps)
        self.updates = 0

    # ------------------------------------------------------------------ acting
    def _tensors(self, obs: Any, prefix: str = "") -> tuple[torch.Tensor, ...]:
        """(heightmap, points, candidates, mask) of a mapping or batch as device tensors."""
        names = ("heightmap", "points", "candidates", "mask")
        out = [torch.as_tensor(np.asarray(_field(obs, prefix + n)), device=self.device) for n in names]
        return out[0].float(), out[1].float(), out[2].float(), out[3].bool()

    @torch.no_grad()
    def q_values(self, obs: Any, explore: bool = False) -> torch.Tensor:
        """(B, N) Q values of a batch of observations; ``-inf`` on masked rows.

        Args:
            obs: mapping (or object) with ``heightmap`` (B, nx, ny), ``points`` (B, P, 3),
                ``candidates`` (B, N, 4) and ``mask`` (B, N).
            explore: sample fresh parameter noise (training) instead of the noise-free means.
        """
        was_training = self.online.training
        self.online.train(explore)
        if explore:
            self.online.reset_noise()
        try:
            return self.online(*self._tensors(obs))[1]
        finally:
            self.online.train(was_training)

    def act(self, obs: Any, explore: bool = True) -> np.ndarray:
        """(B,) int64 argmax over valid candidates; -1 for an observation without any.

        With ``explore`` fresh parameter noise is drawn and used (Rainbow's exploration);
        without, the noise-free means.
        """
        q = self.q_values(obs, explore)
        idx = q.argmax(dim=1)
        return torch.where(torch.isfinite(q).any(dim=1), idx, -1).cpu().numpy()

    # ------------------------------------------------------------------ learning
    def update(self, batch: TransitionBatch) -> dict[str, Any]:
        """One Rainbow update on a sampled batch.

        Returns:
            Scalars ``loss`` (IS-weighted), ``loss_unweighted``, ``q_taken`` (mean Q of the
            taken actions), ``grad_norm``, ``updates``; and ``priorities`` (B,) numpy, the
            per-sample cross-entropy to feed :meth:`ReplayBuffer.update_priorities`.
        """
        state = self._tensors(batch)
        next_state = self._tensors(batch, prefix="next_")
        dev = self.device
        action = torch.as_tensor(batch.action, device=dev).long()
        reward = torch.as_tensor(batch.reward, device=dev).float()
        gamma_n = torch.as_tensor(batch.gamma_n, device=dev).float()
        done = torch.as_tensor(batch.done, device=dev).bool()
        weights = torch.as_tensor(batch.weights, device=dev).float()
        rows = torch.arange(action.numel(), device=dev)

        # 1. Noisy nets: fresh parameter noise for this update, online and target.
        self.online.train()
        self.online.reset_noise()
        self.target.train()
        self.target.reset_noise()

        with torch.no_grad():
            # 2. Double Q: the ONLINE net picks a* = argmax over the valid next candidates
            #    (masked Q is -inf, so padding can never be chosen) ...
            _, next_q_online = self.online(*next_state)
            next_action = next_q_online.argmax(dim=1)
            # ... a terminal transition or a next state without valid candidates bootstraps 0.
            terminal = done | ~next_state[3].any(dim=1)
            # 3. ... and the TARGET net supplies the distribution of a*.
            next_log_p, _ = self.target(*next_state)
            next_probs = next_log_p[rows, next_action].exp()
            # 4. Distributional n-step Bellman target r + γ^n z, projected onto the support.
            target_probs = project_distribution(next_probs, reward, gamma_n, terminal, self.online.support)

        # 5. Dueling, distributional online estimate of the taken action.
        log_p, q = self.online(*state)
        log_p_taken = log_p[rows, action]
        # 6. Cross-entropy to the projected target, weighted by the prioritised-replay IS weights.
        per_sample = -(target_probs * log_p_taken).sum(dim=1)
        loss = (weights * per_sample).mean()

        # 7. Adam step with global-norm gradient clipping.
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.online.parameters(), self.cfg.grad_clip)
        self.optimizer.step()

        # 8. Target network: hard copy every ``target_update`` updates, or soft every update.
        self.updates += 1
        self._update_target()
        return {
            "loss": float(loss.detach()),
            "loss_unweighted": float(per_sample.detach().mean()),
            "q_taken": float(q.detach()[rows, action].mean()),
            "grad_norm": float(grad_norm),
            "updates": self.updates,
            # 9. New priorities: the per-sample loss, as in Rainbow (KL up to a constant).
            "priorities": per_sample.detach().cpu().numpy().astype(np.float64),
        }

    def _update_target(self) -> None:
        if self.cfg.tau < 1.0:
            with torch.no_grad():
                for p_t, p in zip(self.target.parameters(), self.online.parameters()):
                    p_t.lerp_(p, self.cfg.tau)
        elif self.updates % max(self.cfg.target_update, 1) == 0:
            self.target.load_state_dict(self.online.state_dict())

    def beta(self) -> float:
        """The current importance-sampling exponent (annealed over ``beta_steps`` updates)."""
        return linear_beta(self.updates, self.cfg.beta0, self.cfg.beta_steps)

    def train_step(self, replay: ReplayBuffer) -> dict[str, Any]:
        """Sample a batch with the annealed β, :meth:`update`, and write back priorities."""
        batch = replay.sample(self.cfg.batch_size, self.beta())
        metrics = self.update(batch)
        replay.update_priorities(batch.indices, metrics["priorities"])
        return metrics

    # ------------------------------------------------------------------ state
    def policy_state_dict(self) -> dict[str, torch.Tensor]:
        """The online network's weights (what actors and the shipped policy need)."""
        return {k: v.detach().cpu().clone() for k, v in self.online.state_dict().items()}

    def config_dict(self) -> dict[str, Any]:
        """JSON-able ``{"net": ..., "rainbow": ...}`` for checkpoints."""
        return {"net": to_dict(self.net_cfg), "rainbow": to_dict(self.cfg)}

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: both nets, Adam, counters and noise generators.

        Tensors, numbers and dicts only: loadable with ``weights_only=True``.
        """
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "counters": {"updates": int(self.updates)},
            "noise": {"online": self.online.noise_gen.get_state(), "target": self.target.noise_gen.get_state()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Inverse of :meth:`state_dict`; a missing part is an error naming it."""
        missing = [k for k in ("online", "target", "optimizer", "counters") if k not in state]
        if missing:
            raise KeyError(f"Learner.load_state_dict: state lacks {', '.join(missing)}")
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["counters"]["updates"])
        if "noise" in state:
            self.online.noise_gen.set_state(state["noise"]["online"])
            self.target.noise_gen.set_state(state["noise"]["target"])
