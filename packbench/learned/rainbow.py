"""Rainbow learner of the placement policy, with DQfD's demonstration loss (docs/method/policies.md).

All six Rainbow components (Hessel et al., 2018): double Q, prioritised replay (importance
weights, see :mod:`packbench.learned.replay`), n-step returns (computed in the replay), dueling
and distributional C51 heads and noisy nets (:mod:`packbench.learned.networks`). One
:meth:`Learner.update` computes the whole loss of a step — the n-step distributional TD loss on a
replay batch plus, when a demonstration batch is given, DQfD's large-margin loss (Hester et al.,
2018; :mod:`packbench.learned.demos`) — and takes **one** Adam step on it; it reads top to bottom
in the paper's order, after CleanRL's ``rainbow_atari.py``. The target network is synced by the
training loop (:meth:`Learner.sync_target`), as in CleanRL.

Unlike the reference code, the next-state argmax runs over **valid** actions only: padding rows
are never bootstrapped from, and a terminal transition or a next state without any valid action
bootstraps 0.

The learner knows nothing about processes: actors act with a copy of the online network loaded
from :meth:`Learner.policy_state_dict`; the loop samples the batches and writes the returned
priorities back to its replays.

Extension point: more than one network
--------------------------------------
The learner trains a set of named Q networks with one optimiser; the placement network
``"place"`` (:data:`PLACEMENT`) is built by the constructor. A second network — the ordering
policy π_s, trained jointly with π — is added with :meth:`Learner.add_network`, and the loop of
:func:`packbench.learned.train.train` gets its replay memory under the same name; every update
then sums both networks' losses into the one step. What a caller provides:

* **network** (online and target copy): ``forward(*batch.inputs()) -> (log_probs (B, A, atoms),
  q (B, A))`` with ``-inf`` Q on invalid actions, whose **last input is the (B, A) bool mask of
  valid actions**; ``reset_noise()``; a ``support`` buffer (atoms,) of the return support; a
  ``noise_gen`` (``torch.Generator``, saved with checkpoints). Parameters shared with another
  registered network (e.g. π's PointNet inside π_s) are optimised once.
* **replay**: ``sample(batch_size, beta)`` returning a batch with ``inputs()`` /
  ``next_inputs()`` (numpy arrays in ``forward``'s order; the next mask all False where
  ``done``), ``action`` (B,) int64, ``reward`` (B,) n-step return, ``gamma_n`` (B,), ``done``
  (B,) bool, ``weights`` (B,) importance weights and ``indices``; plus ``update_priorities``.
  :class:`~packbench.learned.replay.NStepReplay` supplies the n-step windows per stream, the
  sum-tree and persistence; a subclass only stores and gathers its own observation arrays. One
  row per decision of that network, one stream per environment, so n-step returns run over the
  joint decisions (π_s's pick and π's placement of it share the step's reward).
* **memory** for the loop (like :class:`~packbench.learned.replay.Memory`): ``replay``, ``demo``
  (or None), ``add(row)`` for one actor row and ``buffers()`` for checkpoints (saved as
  ``<name>_replay.npz`` beside the placement network's ``replay.npz``); the actors send its rows
  under its name in the ``rows`` of each :func:`~packbench.learned.actors.actor_message`.
* **loss**: the distributional TD loss is shared (it only uses the batch fields above); an
  optional :class:`DemoLoss` adds the large-margin term on that network's demonstration batch.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol

import numpy as np
import torch
from torch import nn

from packbench.config import to_dict
from packbench.learned.config import PLACEMENT
from packbench.learned.demos import margin_loss
from packbench.learned.networks import CandidateQNet, NetConfig
from packbench.learned.replay import linear_beta

__all__ = ["RainbowConfig", "Learner", "DemoLoss", "QNetwork", "Update", "Batch", "PLACEMENT",
           "project_distribution"]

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



class Batch(Protocol):
    """What a replay's ``sample`` returns, for any network the learner trains (numpy arrays).

    ``inputs()`` / ``next_inputs()`` are the network's ``forward`` arguments in order, the last
    one the (B, A) bool mask of valid actions (all False in ``next_inputs()`` where ``done``).
    """

    action: np.ndarray
    reward: np.ndarray
    gamma_n: np.ndarray
    done: np.ndarray
    weights: np.ndarray
    indices: np.ndarray

    def inputs(self) -> tuple[np.ndarray, ...]:
        """The network's inputs of the sampled states."""
        ...

    def next_inputs(self) -> tuple[np.ndarray, ...]:
        """The network's inputs of their next states."""
        ...


@dataclass(frozen=True)
class DemoLoss:
    """DQfD's large-margin term on a demonstration batch, added to the update's loss.

    Attributes:
        weight: λ, the term's weight against the TD loss.
        margin: m, in return units (see :func:`~packbench.learned.demos.margin_loss`).
        same: optional ``(inputs tensors, expert (B,)) -> (B, A) bool``: actions that act exactly
            like the expert's (spared the margin), e.g.
            :func:`~packbench.learned.demos.same_placement`.
    """

    weight: float = 1.0
    margin: float = 0.2
    same: Callable[[tuple[torch.Tensor, ...], torch.Tensor], torch.Tensor] | None = None


@dataclass
class QNetwork:
    """One network the learner trains: its online and target copies and its demonstration loss."""

    online: nn.Module
    target: nn.Module
    demo: DemoLoss | None = None


@dataclass
class Update:
    """The outcome of one :meth:`Learner.update`.

    Attributes:
        loss: the total loss of the step (every network's TD and demonstration terms).
        grad_norm: global gradient L2 norm before clipping.
        updates: the learner's update count after the step.
        priorities: per network name, (B,) new priorities of its replay batch (the per-sample
            cross-entropy, as in Rainbow) for ``update_priorities``.
        metrics: per network name: ``loss`` (IS-weighted TD loss), ``loss_unweighted``,
            ``q_taken`` (mean Q of the taken actions) and, with a demonstration batch,
            ``margin_loss`` (weighted by λ and the step's ``demo_scale``).
    """

    loss: float
    grad_norm: float
    updates: int
    priorities: dict[str, np.ndarray] = field(default_factory=dict)
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)


class Learner:
    """Named Q networks (online + target), one Adam optimiser, and the Rainbow + DQfD update.

    Args:
        net_cfg: architecture of the placement network :data:`PLACEMENT` (its ``seed`` seeds
            the online net; the target net's noise uses ``seed + 1``).
        cfg: learner hyper-parameters.
        device: torch device (``"cpu"`` here).
        demo: the placement network's demonstration loss, or None (no margin term).
    """

    def __init__(self, net_cfg: NetConfig, cfg: RainbowConfig = RainbowConfig(), device: str = "cpu",
                 demo: DemoLoss | None = None):
        self.net_cfg, self.cfg, self.device = net_cfg, cfg, torch.device(device)
        self.nets: dict[str, QNetwork] = {}
        self.optimizer: torch.optim.Optimizer | None = None
        self.updates = 0
        online = CandidateQNet(net_cfg)
        target = CandidateQNet(dataclasses.replace(net_cfg, seed=net_cfg.seed + 1))
        target.load_state_dict(online.state_dict())
        self.add_network(PLACEMENT, online, target, demo)

    def add_network(self, name: str, online: nn.Module, target: nn.Module, demo: DemoLoss | None = None) -> None:
        """Train another network in the same updates (see the module docstring for its contract).

        Args:
            name: the network's name; the loop's replay memory for it has the same name.
            online: the copy that learns and acts.
            target: the copy that supplies bootstrap distributions (it starts as the caller
                made it: load the online weights into it first if they should start equal).
            demo: its demonstration loss, or None.

        Raises:
            ValueError: the name is taken, or updates have already run (the optimiser's state
                would not cover the new parameters from the start).
        """
        if name in self.nets:
            raise ValueError(f"Learner.add_network: a network named {name!r} is already trained")
        if self.updates:
            raise ValueError(f"Learner.add_network: add {name!r} before the first update")
        online, target = online.to(self.device), target.to(self.device)
        for p in target.parameters():
            p.requires_grad_(False)
        known = {id(p) for net in self.nets.values() for p in net.online.parameters()}
        new = [p for p in online.parameters() if id(p) not in known]  # shared encoders: optimised once
        if self.optimizer is None:
            self.optimizer = torch.optim.Adam(new, lr=self.cfg.lr, eps=self.cfg.adam_eps)
        elif new:
            self.optimizer.add_param_group({"params": new})
        self.nets[name] = QNetwork(online, target, demo)

    @property
    def online(self) -> CandidateQNet:
        """The placement network's online copy (what actors and the shipped policy use)."""
        return self.nets[PLACEMENT].online

    @property
    def target(self) -> CandidateQNet:
        """The placement network's target copy."""
        return self.nets[PLACEMENT].target

    # ------------------------------------------------------------------ acting
    def _tensors(self, arrays: tuple[np.ndarray, ...]) -> tuple[torch.Tensor, ...]:
        """Numpy inputs as device tensors: bool arrays stay bool, everything else float32."""
        out = []
        for a in arrays:
            t = torch.as_tensor(np.asarray(a), device=self.device)
            out.append(t.bool() if t.dtype == torch.bool else t.float())
        return tuple(out)

    @torch.no_grad()
    def q_values(self, obs: Mapping[str, Any], explore: bool = False) -> torch.Tensor:
        """(B, N) placement Q values of a batch of observations; ``-inf`` on masked rows.

        Args:
            obs: mapping with ``heightmap`` (B, nx, ny), ``points`` (B, P, 3), ``candidates``
                (B, N, 4) and ``mask`` (B, N).
            explore: sample fresh parameter noise (training) instead of the noise-free means.
        """
        was_training = self.online.training
        self.online.train(explore)
        if explore:
            self.online.reset_noise()
        try:
            return self.online(*self._tensors(tuple(obs[k] for k in ("heightmap", "points", "candidates", "mask"))))[1]
        finally:
            self.online.train(was_training)

    def act(self, obs: Mapping[str, Any], explore: bool = True) -> np.ndarray:
        """(B,) int64 argmax over valid candidates; -1 for an observation without any.

        With ``explore`` fresh parameter noise is drawn and used (Rainbow's exploration);
        without, the noise-free means.
        """
        q = self.q_values(obs, explore)
        idx = q.argmax(dim=1)
        return torch.where(torch.isfinite(q).any(dim=1), idx, -1).cpu().numpy()

    # ------------------------------------------------------------------ learning
    def update(self, batches: Mapping[str, Batch], demos: Mapping[str, Batch] | None = None,
               demo_scale: float = 1.0) -> Update:
        """One update: every network's TD loss (+ demonstration loss), one Adam step.

        Args:
            batches: per network name, a replay batch sampled with :meth:`beta`.
            demos: per network name, a demonstration batch for its :class:`DemoLoss` (only
                networks with one; leave a network out to skip its margin term this step).
            demo_scale: factor on every demonstration loss's weight λ this step (the
                schedule's ``demo_anneal`` ramp).

        Raises:
            ValueError: no replay batch at all.
            KeyError: a batch for a network that is not registered, or a demonstration batch
                for one without a replay batch here or without a demonstration loss.
        """
        demos = dict(demos or {})
        if not batches:
            raise ValueError("Learner.update: no replay batch to learn from")
        unknown = sorted(set(batches) - set(self.nets))
        if unknown:
            raise KeyError(f"Learner.update: no network named {', '.join(unknown)} "
                           f"(registered: {', '.join(self.nets)})")
        stray = sorted(k for k in demos if k not in batches or self.nets[k].demo is None)
        if stray:
            raise KeyError(f"Learner.update: demonstration batch for {', '.join(stray)}, which has no replay "
                           "batch in this update or no demonstration loss")
        # 1. Noisy nets: fresh parameter noise for this update, online and target.
        for name in batches:
            net = self.nets[name]
            net.online.train()
            net.online.reset_noise()
            net.target.train()
            net.target.reset_noise()
        out = Update(0.0, 0.0, self.updates)
        total = None
        for name, batch in batches.items():
            net = self.nets[name]
            loss, per_sample, q_taken = self._td_loss(net, batch)
            out.metrics[name] = {"loss": float(loss.detach()), "loss_unweighted": float(per_sample.mean()),
                                 "q_taken": q_taken}
            # New priorities: the per-sample loss, as in Rainbow (KL up to a constant).
            out.priorities[name] = per_sample.cpu().numpy().astype(np.float64)
            if name in demos:
                # 7. DQfD: the expert's Q leads every other valid action by the margin.
                margin = demo_scale * self._demo_loss(net, demos[name])
                out.metrics[name]["margin_loss"] = float(margin.detach())
                loss = loss + margin
            total = loss if total is None else total + loss

        # 8. One Adam step on the whole loss, with global-norm gradient clipping.
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        grad_norm = torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
        self.optimizer.step()
        self.updates += 1
        out.loss, out.grad_norm, out.updates = float(total.detach()), float(grad_norm), self.updates
        return out

    def _td_loss(self, net: QNetwork, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, float]:
        """(IS-weighted loss, per-sample cross-entropy (B,) detached, mean Q taken) of one batch."""
        state, next_state = self._tensors(batch.inputs()), self._tensors(batch.next_inputs())
        dev = self.device
        action = torch.as_tensor(batch.action, device=dev).long()
        reward = torch.as_tensor(batch.reward, device=dev).float()
        gamma_n = torch.as_tensor(batch.gamma_n, device=dev).float()
        done = torch.as_tensor(batch.done, device=dev).bool()
        weights = torch.as_tensor(batch.weights, device=dev).float()
        rows = torch.arange(action.numel(), device=dev)
        with torch.no_grad():
            # 2. Double Q: the ONLINE net picks a* = argmax over the valid next actions
            #    (masked Q is -inf, so padding can never be chosen) ...
            _, next_q_online = net.online(*next_state)
            next_action = next_q_online.argmax(dim=1)
            # ... a terminal transition or a next state without valid actions bootstraps 0.
            terminal = done | ~next_state[-1].any(dim=1)
            # 3. ... and the TARGET net supplies the distribution of a*.
            next_log_p, _ = net.target(*next_state)
            next_probs = next_log_p[rows, next_action].exp()
            # 4. Distributional n-step Bellman target r + γ^n z, projected onto the support.
            target_probs = project_distribution(next_probs, reward, gamma_n, terminal, net.online.support)
        # 5. Dueling, distributional online estimate of the taken action.
        log_p, q = net.online(*state)
        log_p_taken = log_p[rows, action]
        # 6. Cross-entropy to the projected target, weighted by the prioritised-replay IS weights.
        per_sample = -(target_probs * log_p_taken).sum(dim=1)
        loss = (weights * per_sample).mean()
        return loss, per_sample.detach(), float(q.detach()[rows, action].mean())

    def _demo_loss(self, net: QNetwork, batch: Batch) -> torch.Tensor:
        """λ times the large-margin loss of the online net on a demonstration batch."""
        inputs = self._tensors(batch.inputs())
        _, q = net.online(*inputs)
        expert = torch.as_tensor(batch.action, device=self.device).long()
        same = net.demo.same(inputs, expert) if net.demo.same is not None else None
        return net.demo.weight * margin_loss(q, inputs[-1], expert, net.demo.margin, same)

    def sync_target(self) -> None:
        """Target networks: hard copy every ``target_update`` updates, or a soft step when ``tau < 1``.

        The loop calls it after every update (soft: ``θ' <- τ θ + (1 - τ) θ'``).
        """
        for net in self.nets.values():
            if self.cfg.tau < 1.0:
                with torch.no_grad():
                    for p_t, p in zip(net.target.parameters(), net.online.parameters()):
                        p_t.lerp_(p, self.cfg.tau)
            elif self.updates % max(self.cfg.target_update, 1) == 0:
                net.target.load_state_dict(net.online.state_dict())

    def beta(self) -> float:
        """The current importance-sampling exponent (annealed over ``beta_steps`` updates)."""
        return linear_beta(self.updates, self.cfg.beta0, self.cfg.beta_steps)

    # ------------------------------------------------------------------ state
    def policy_state_dict(self, name: str = PLACEMENT) -> dict[str, torch.Tensor]:
        """The online weights of network ``name`` (what actors and the shipped policy need)."""
        return {k: v.detach().cpu().clone() for k, v in self.nets[name].online.state_dict().items()}

    def config_dict(self) -> dict[str, Any]:
        """JSON-able ``{"net": ..., "rainbow": ...}`` for checkpoints."""
        return {"net": to_dict(self.net_cfg), "rainbow": to_dict(self.cfg)}

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: every network, Adam, counters and noise generators.

        The placement network's copies are ``online`` / ``target`` (the checkpoint layout of a
        one-network learner); any other network's are under ``networks.<name>``. Tensors,
        numbers and dicts only: loadable with ``weights_only=True``.
        """
        place = self.nets[PLACEMENT]
        state = {
            "online": place.online.state_dict(),
            "target": place.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "counters": {"updates": int(self.updates)},
            "noise": {"online": place.online.noise_gen.get_state(), "target": place.target.noise_gen.get_state()},
        }
        others = {name: {"online": n.online.state_dict(), "target": n.target.state_dict(),
                         "noise": {"online": n.online.noise_gen.get_state(), "target": n.target.noise_gen.get_state()}}
                  for name, n in self.nets.items() if name != PLACEMENT}
        if others:
            state["networks"] = others
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Inverse of :meth:`state_dict`; a missing part (or network) is an error naming it."""
        missing = [k for k in ("online", "target", "optimizer", "counters") if k not in state]
        missing += [f"networks.{name}" for name in self.nets if name != PLACEMENT
                    and name not in state.get("networks", {})]
        if missing:
            raise KeyError(f"Learner.load_state_dict: state lacks {', '.join(missing)}")
        parts = {PLACEMENT: state, **state.get("networks", {})}
        for name, net in self.nets.items():
            part = parts[name]
            net.online.load_state_dict(part["online"])
            net.target.load_state_dict(part["target"])
            if "noise" in part:
                net.online.noise_gen.set_state(part["noise"]["online"])
                net.target.noise_gen.set_state(part["noise"]["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["counters"]["updates"])
