"""Soft actor-critic with automatic entropy adjustment (Algorithm 1 of Haarnoja et al. 2018).

One update computes the three losses of the paper at the current parameters in two independent halves: the
critic half (the target under ``no_grad``, then J_Q) and the policy half (J_pi, which sees the critics with
detached weights and a detached alpha, and J(alpha), which sees a detached log pi). The halves share no graph,
so each parameter receives exactly the gradient of its own objective, as with three separate backward passes,
at about two thirds of the cost; and with ``split_update`` the two halves run side by side on two threads,
each with its own backward pass (torch's intra-op threads scale poorly on these small matrices: see
:func:`minitaur_hil.rl.cpu_tuning.learner_threads`).
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor, wait
from contextlib import AbstractContextManager, nullcontext
from typing import Any, Literal, NamedTuple

import numpy as np
import torch

from minitaur_hil.rl.config import SACConfig
from minitaur_hil.rl.cpu_tuning import cpu_has_native_bf16, tune_malloc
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


class _CriticHalf(NamedTuple):
    loss: torch.Tensor
    q: torch.Tensor  # (2, batch), detached
    target_q: torch.Tensor
    proj: torch.Tensor  # the critics' observation projection, for a policy half run after this one


class _Masks(NamedTuple):
    """The critics' dropout masks of one update (all None without dropout)."""

    target: list[torch.Tensor] | None  # target critics at (s', a')
    critic: list[torch.Tensor] | None  # critics at (s, a), in J_Q
    policy: list[torch.Tensor] | None  # critics at (s, pi(s)), in J_pi; None in critic-only updates


class _PolicyHalf(NamedTuple):
    actor_loss: torch.Tensor
    alpha_loss: torch.Tensor
    entropy: torch.Tensor
    q_pi: torch.Tensor


Precision = Literal["auto", "fp32", "bf16"]


def resolve_precision(precision: Precision, device: torch.device) -> Literal["fp32", "bf16"]:
    """``"auto"``: bf16 matmuls where they are native (a CPU with bf16 dot-product instructions, a GPU with bf16),
    fp32 elsewhere (a CPU that would emulate bf16 runs it slower than fp32)."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_native_bf16() else "fp32"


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
    :param split_update: run the critic half and the policy half of each update on two threads (CPU).
        Results are bit-identical to the serial update at the same intra-op thread count.
    :param precision: the update's matmuls in ``"bf16"`` (autocast) or ``"fp32"``; ``"auto"`` as
        :func:`resolve_precision`. Weights, optimiser state, targets, Q values, log-probabilities, losses and
        the temperature stay fp32 either way (only the GEMMs' inputs are rounded to bf16), so checkpoints and
        the numpy export are the same fp32 tensors. Acting (:meth:`act`) is always fp32, as on the robot.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        cfg: SACConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        tune_allocator: bool = True,
        split_update: bool = False,
        precision: Precision = "fp32",
    ) -> None:
        self.cfg = cfg if cfg is not None else SACConfig()
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.device = resolve_device(device)
        self.precision = resolve_precision(precision, self.device)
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
        self.split_update = split_update and self.device.type == "cpu"
        self._policy_thread: ThreadPoolExecutor | None = None

    def close(self) -> None:
        """Stop the policy half's thread (idempotent; a later split update starts it again)."""
        if self._policy_thread is not None:
            self._policy_thread.shutdown(wait=True)
            self._policy_thread = None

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

    def _matmul_precision(self) -> AbstractContextManager[Any]:
        """The update's forward passes under bf16 autocast, or as they are. Autocast is per thread: each half
        of a split update enters it on its own thread."""
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return nullcontext()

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
        alpha = self.log_alpha.detach().exp()
        # Every random draw of both halves (action noise, dropout masks) is made here, in one order, so that
        # threads cannot reorder the generator.
        gen, n = self.generator, obs.shape[0]
        shape = (n, self.act_dim)
        noise_next = torch.randn(shape, generator=gen, device=self.device)
        noise_pi = torch.randn(shape, generator=gen, device=self.device) if do_actor else None
        masks = _Masks(
            self.critic.dropout_masks(n, gen),
            self.critic.dropout_masks(n, gen),
            self.critic.dropout_masks(n, gen) if do_actor else None,
        )

        self.optimizer.zero_grad()
        policy: _PolicyHalf | None = None
        if noise_pi is not None and self.split_update:
            if self._policy_thread is None:
                self._policy_thread = ThreadPoolExecutor(1, thread_name_prefix="sac-policy-half")
            pending: Future[_PolicyHalf] = self._policy_thread.submit(
                self._policy_half, obs, noise_pi, alpha, masks.policy
            )
            try:
                critic = self._critic_half(obs, act, rew, next_obs, term, noise_next, alpha, masks)
            except BaseException:
                wait([pending])  # never leave the other half running into the next update
                raise
            policy = pending.result()
        else:
            critic = self._critic_half(obs, act, rew, next_obs, term, noise_next, alpha, masks)
            if noise_pi is not None:
                policy = self._policy_half(obs, noise_pi, alpha, masks.policy, critic.proj)
        self.optimizer.step(None if policy is not None else ("critic",))
        with torch.no_grad():
            self._target_flat.lerp_(self._critic_flat, cfg.tau)
        self.num_updates += 1

        nan = torch.full((), float("nan"), device=self.device)
        values = torch.stack(
            [
                critic.loss.detach(),
                nan if policy is None else policy.actor_loss,
                nan if policy is None else policy.alpha_loss,
                alpha,
                nan if policy is None else policy.entropy,
                torch.tensor(self.target_entropy, device=self.device),
                critic.q[0].mean(),
                critic.q[1].mean(),
                nan if policy is None else policy.q_pi,
                critic.target_q.mean(),
            ]
        ).tolist()  # one host sync per update for all metrics
        metrics = dict(zip(METRIC_KEYS, values, strict=True))
        metrics["update_time_s"] = time.perf_counter() - t0
        return metrics

    def _critic_half(
        self,
        obs: torch.Tensor,
        act: torch.Tensor,
        rew: torch.Tensor,
        next_obs: torch.Tensor,
        term: torch.Tensor,
        noise_next: torch.Tensor,
        alpha: torch.Tensor,
        masks: _Masks,
    ) -> _CriticHalf:
        """J_Q and its backward pass (gradients reach the critics only)."""
        with torch.no_grad(), self._matmul_precision():
            next_a, next_logp = self.actor.sample_from_noise(next_obs, noise_next)
            q_next = self.critic_target(next_obs, next_a, masks=masks.target).min(dim=0).values
        target_q = rew + self.cfg.gamma * (1.0 - term) * (q_next - alpha * next_logp)  # fp32
        with self._matmul_precision():
            proj = self.critic.project_obs(obs)  # shared by Q(s, a) and, in a serial update, Q(s, pi(s))
            q = self.critic.from_projection(proj, act, masks=masks.critic)
        # 0.5 * sum over both critics of the MSE (the paper's J_Q per critic; SB3's scaling).
        loss = 0.5 * (q - target_q).square().mean(dim=1).sum()
        loss.backward()
        return _CriticHalf(loss.detach(), q.detach(), target_q, proj.detach())

    def _policy_half(
        self,
        obs: torch.Tensor,
        noise: torch.Tensor,
        alpha: torch.Tensor,
        masks: list[torch.Tensor] | None,
        proj: torch.Tensor | None = None,
    ) -> _PolicyHalf:
        """J_pi and J(alpha) and their backward pass (gradients reach the policy and log alpha only).

        ``proj`` is the critic half's observation projection; without it (the halves run side by side) it is
        computed again here, from the same weights, so the result is the same.
        """
        with self._matmul_precision():
            a_pi, logp = self.actor.sample_from_noise(obs, noise)
            if proj is None:
                proj = self.critic.project_obs(obs, detach_weights=True)
            q_pi = self.critic.from_projection(proj, a_pi, detach_weights=True, masks=masks).min(dim=0).values
        actor_loss = (alpha * logp - q_pi).mean()
        gap = logp.detach() + self.target_entropy
        if self.cfg.alpha_loss == "log_alpha":
            alpha_loss = -(self.log_alpha * gap).mean()
        else:
            alpha_loss = -(self.log_alpha.exp() * gap).mean()
        torch.autograd.backward(actor_loss + alpha_loss)
        return _PolicyHalf(
            actor_loss.detach(), alpha_loss.detach(), -logp.detach().mean(), q_pi.detach().mean()
        )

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
