"""Soft actor-critic with automatic entropy adjustment (Algorithm 1 of Haarnoja et al. 2018).

One update computes the three losses of the paper at the current parameters and takes one backward pass of
their sum: the critic target is built under ``no_grad``, the policy loss sees the critics with detached weights
and a detached alpha, and the temperature loss sees a detached log pi. Each parameter therefore receives exactly
the gradient of its own objective, as with three separate backward passes, at about two thirds of the cost.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from minitaur_hil.rl.config import SACConfig
from minitaur_hil.rl.cpu_tuning import tune_malloc
from minitaur_hil.rl.flat_adam import FlatAdam, bind_to_flat, flatten_parameters
from minitaur_hil.rl.networks import GaussianActor, TwinCritic
from minitaur_hil.rl.replay import Batch

#: Keys of the dict returned by :meth:`SACAgent.update` (besides ``update_time_s``), in order.
METRIC_KEYS = (
    "critic_loss",
    "actor_loss",
    "alpha_loss",
    "alpha",
    "entropy",
    "target_entropy",
    "q1",
    "q2",
    "q_pi",
    "target_q",
)


def resolve_device(device: str | torch.device) -> torch.device:
    """``"auto"`` picks cuda when present; anything else is passed to torch.device."""
    if isinstance(device, str) and device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


class SACAgent:
    """Policy, twin critics with target copies, temperature, and their optimisers.

    :param obs_dim: observation size (112 on the Minitaur).
    :param act_dim: action size; actions are in [-1, 1]^act_dim.
    :param cfg: hyperparameters (paper defaults).
    :param device: "cpu", "cuda", "cuda:1" or "auto".
    :param seed: seeds parameter initialisation and the agent's own sampling generator.
    :param tune_allocator: on CPU, raise glibc's malloc thresholds for the whole process (see cpu_tuning.py;
        ~20 % faster updates).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        cfg: SACConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        tune_allocator: bool = True,
    ) -> None:
        self.cfg = cfg if cfg is not None else SACConfig()
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.device = resolve_device(device)
        self.target_entropy = self.cfg.resolved_target_entropy(act_dim)
        if tune_allocator and self.device.type == "cpu":
            tune_malloc()
        init_gen = torch.Generator().manual_seed(seed) if seed is not None else None
        with torch.random.fork_rng(devices=[]):
            if init_gen is not None:
                torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=init_gen)))
            self.actor = GaussianActor(
                obs_dim, act_dim, self.cfg.hidden_sizes, self.cfg.log_std_min, self.cfg.log_std_max
            ).to(self.device)
            self.critic = TwinCritic(
                obs_dim, act_dim, self.cfg.hidden_sizes, self.cfg.critic_dropout, self.cfg.critic_layer_norm
            ).to(self.device)
        self.critic_target = TwinCritic(
            obs_dim, act_dim, self.cfg.hidden_sizes, self.cfg.critic_dropout, self.cfg.critic_layer_norm
        ).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.tensor(self.cfg.init_log_alpha, device=self.device, requires_grad=True)
        # All trainable tensors live in one flat buffer and one Adam with a segment per objective (policy,
        # critics, temperature): a few large kernels per step instead of ~15 per tensor (see flat_adam.py).
        flat, grad, segments = flatten_parameters(
            [
                ("actor", list(self.actor.parameters())),
                ("critic", list(self.critic.parameters())),
                ("alpha", [self.log_alpha]),
            ]
        )
        lrs = {"actor": self.cfg.actor_lr, "critic": self.cfg.critic_lr, "alpha": self.cfg.alpha_lr}
        for seg in segments:
            seg.lr = lrs[seg.name]
        self.optimizer = FlatAdam(flat, grad, segments, eps=self.cfg.adam_eps)
        critic_seg = next(s for s in segments if s.name == "critic")
        self._critic_flat = flat[critic_seg.start : critic_seg.end]
        self._target_flat = bind_to_flat(list(self.critic_target.parameters()))
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed if seed is not None else int(np.random.default_rng().integers(2**62)))
        self.num_updates = 0

    @property
    def alpha(self) -> float:
        """The current temperature exp(beta)."""
        return float(self.log_alpha.detach().exp())

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Action(s) in [-1, 1] for one observation (obs_dim,) or a batch (n, obs_dim), as float32."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        with torch.no_grad():
            if deterministic:
                a = self.actor.deterministic(x)
            else:
                a, _ = self.actor.sample(x, self.generator)
        out: np.ndarray = a.cpu().numpy()
        return out

    def _tensors(self, batch: Batch) -> tuple[torch.Tensor, ...]:
        dev = self.device
        return tuple(
            torch.as_tensor(np.asarray(x, dtype=np.float32), device=dev)
            for x in (batch.obs, batch.actions, batch.rewards, batch.next_obs, batch.terminated)
        )

    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step on critics, policy and temperature, then the Polyak update of the targets.

        Transitions with ``terminated`` do not bootstrap; time-limit truncations do (their next_obs is real).
        Returns the losses, alpha, the policy entropy estimate -E[log pi] and its target, mean Q values and the
        wall time of the step.
        """
        t0 = time.perf_counter()
        cfg = self.cfg
        obs, act, rew, next_obs, term = self._tensors(batch)
        do_actor = self.num_updates % cfg.actor_update_interval == 0
        log_alpha = self.log_alpha
        alpha = log_alpha.detach().exp()

        with torch.no_grad():
            next_a, next_logp = self.actor.sample(next_obs, self.generator)
            q_next = self.critic_target(next_obs, next_a).min(dim=0).values
            target_q = rew + cfg.gamma * (1.0 - term) * (q_next - alpha * next_logp)

        proj = self.critic.project_obs(obs)  # shared by Q(s, a) and Q(s, pi(s))
        q = self.critic.from_projection(proj, act)
        # 0.5 * sum over both critics of the MSE (the paper's J_Q per critic; SB3's scaling).
        critic_loss = 0.5 * (q - target_q).square().mean(dim=1).sum()
        total = critic_loss
        if do_actor:
            a_pi, logp = self.actor.sample(obs, self.generator)
            q_pi = self.critic.from_projection(proj.detach(), a_pi, detach_weights=True).min(dim=0).values
            actor_loss = (alpha * logp - q_pi).mean()
            gap = logp.detach() + self.target_entropy
            if cfg.alpha_loss == "log_alpha":
                alpha_loss = -(log_alpha * gap).mean()
            else:
                alpha_loss = -(log_alpha.exp() * gap).mean()
            total = total + actor_loss + alpha_loss
            entropy = -logp.detach().mean()
            q_pi_mean = q_pi.detach().mean()
        else:
            nan = torch.full((), float("nan"), device=self.device)
            actor_loss = alpha_loss = entropy = q_pi_mean = nan

        self.optimizer.zero_grad()
        total.backward()
        self.optimizer.step(None if do_actor else ("critic",))
        with torch.no_grad():
            self._target_flat.lerp_(self._critic_flat, cfg.tau)
        self.num_updates += 1

        qd = q.detach()
        values = torch.stack(
            [
                critic_loss.detach(),
                actor_loss.detach(),
                alpha_loss.detach(),
                alpha,
                entropy,
                torch.tensor(self.target_entropy, device=self.device),
                qd[0].mean(),
                qd[1].mean(),
                q_pi_mean,
                target_q.mean(),
            ]
        ).tolist()  # one host sync per update for all metrics
        metrics = dict(zip(METRIC_KEYS, values, strict=True))
        metrics["update_time_s"] = time.perf_counter() - t0
        return metrics

    def state_dict(self) -> dict[str, Any]:
        """Everything the agent needs to resume exactly: weights, targets, log alpha, optimiser, generator."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` in place (shapes must match this agent's config)."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])
