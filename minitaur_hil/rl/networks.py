"""Policy and twin-critic networks of SAC.

The twin critics are one module whose weights are stacked along a leading axis of size 2, so both Q
functions run as one batched matmul per layer (``torch.baddbmm``) instead of two separate MLPs: fewer, larger
kernels, which is most of the learner's speed on a small CPU.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn
from torch.nn import functional as nnf

_LOG_2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class GaussianActor(nn.Module):
    """tanh-squashed diagonal Gaussian policy: an MLP gives the mean and log std of u, the action is tanh(u)."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: tuple[int, ...],
        log_std_min: float,
        log_std_max: float,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden_sizes:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        self.trunk = nn.Sequential(*layers)
        self.mean = nn.Linear(width, act_dim)
        self.log_std = nn.Linear(width, act_dim)
        self.act_dim = act_dim
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and clamped log std of the pre-squash Gaussian."""
        h = self.trunk(obs)
        # fp32 from here on: under bf16 autocast the matmuls run in bf16, the distribution's math (log std,
        # log-probabilities, the tanh correction) does not.
        log_std = self.log_std(h).float().clamp(self.log_std_min, self.log_std_max)
        return self.mean(h).float(), log_std

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """tanh(mean): the action used for evaluation and on the robot."""
        mean, _ = self.forward(obs)
        return torch.tanh(mean)

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action in (-1, 1) and its log probability (tanh Jacobian included).

        ``log(1 - tanh(u)^2)`` is computed as ``2 (log 2 - u - softplus(-2u))``, exact and stable for large |u|
        (SB3 adds 1e-6 inside the log instead, which biases the entropy of saturated actions).
        """
        shape = (*obs.shape[:-1], self.act_dim)
        return self.sample_from_noise(obs, torch.randn(shape, generator=generator, device=obs.device))

    def sample_from_noise(self, obs: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`sample` with its standard normal noise ``eps`` given (shape of the action batch)."""
        mean, log_std = self.forward(obs)
        u = mean + log_std.exp() * eps
        gauss_logp = (-0.5 * eps.square() - log_std - _HALF_LOG_2PI).sum(-1)
        squash = (2.0 * (_LOG_2 - u - nnf.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), gauss_logp - squash


class TwinCritic(nn.Module):
    """Two Q(s, a) MLPs evaluated together.

    The first layer is split into an observation part, stored for both critics side by side as one
    (obs_dim, 2 * H1) matrix (one GEMM for both), and an action part (2, act_dim, H1); deeper layers are stored
    as (2, in_k, out_k) and run as one batched matmul. The split lets the update compute the observation
    projection once and reuse it for Q(s, a) and Q(s, pi(s)), and skips the input gradient of the
    observation columns in the policy loss: about 8 % fewer FLOPs per update than concatenating (s, a).

    With ``dropout > 0`` and ``layer_norm`` each hidden layer is Linear -> Dropout -> LayerNorm -> ReLU, the
    DroQ critic (Hiraoka et al. 2022, used by "A Walk in the Park"). The dropout masks are arguments, drawn by
    :meth:`dropout_masks` from the caller's generator rather than from torch's global one: the agent then owns
    every random draw of an update (its checkpoint holds them all), and draws them in one fixed order before
    the two halves of the update run side by side on two threads.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: tuple[int, ...],
        dropout: float = 0.0,
        layer_norm: bool = False,
        n_critics: int = 2,
    ) -> None:
        super().__init__()
        self.n_critics = n_critics
        self.dropout = dropout
        self.layer_norm = layer_norm
        self.hidden_sizes = hidden_sizes
        n, h1 = n_critics, hidden_sizes[0]
        # Same initialisation as nn.Linear: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases.
        bound = 1.0 / math.sqrt(obs_dim + act_dim)
        self.obs_weight = nn.Parameter(torch.empty(obs_dim, n * h1).uniform_(-bound, bound))
        self.act_weight = nn.Parameter(torch.empty(n, act_dim, h1).uniform_(-bound, bound))
        self.first_bias = nn.Parameter(torch.empty(n * h1).uniform_(-bound, bound))
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise([*hidden_sizes, 1]):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))
        self.ln_scales = nn.ParameterList()
        self.ln_shifts = nn.ParameterList()
        if layer_norm:
            for h in hidden_sizes:
                self.ln_scales.append(nn.Parameter(torch.ones(n, 1, h)))
                self.ln_shifts.append(nn.Parameter(torch.zeros(n, 1, h)))

    def dropout_masks(self, batch: int, generator: torch.Generator | None) -> list[torch.Tensor] | None:
        """Inverted-dropout masks for one evaluation of both critics (one per hidden layer, (n_critics, batch,
        H_k), entries 0 or 1 / (1 - p)); None without dropout."""
        if self.dropout == 0.0:
            return None
        keep = 1.0 - self.dropout
        device = self.obs_weight.device
        return [
            torch.empty(self.n_critics, batch, h, device=device)
            .bernoulli_(keep, generator=generator)
            .div_(keep)
            for h in self.hidden_sizes
        ]

    def project_obs(self, obs: torch.Tensor, detach_weights: bool = False) -> torch.Tensor:
        """The observation part of the first layer (bias included), shape (n_critics, batch, H1)."""
        w: torch.Tensor = self.obs_weight
        b: torch.Tensor = self.first_bias
        if detach_weights:
            w, b = w.detach(), b.detach()
        return torch.addmm(b, obs, w).view(obs.shape[0], self.n_critics, -1).transpose(0, 1)

    def from_projection(
        self,
        proj: torch.Tensor,
        act: torch.Tensor,
        detach_weights: bool = False,
        masks: list[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Q values of shape (n_critics, batch) from :meth:`project_obs` output and the actions.

        ``masks`` (from :meth:`dropout_masks`) is required when the critics use dropout.
        """
        if masks is None and self.dropout > 0.0:
            raise ValueError(f"critics with dropout {self.dropout} need the masks of dropout_masks()")
        if masks is not None and len(masks) != len(self.hidden_sizes):
            raise ValueError(f"{len(masks)} dropout masks for {len(self.hidden_sizes)} hidden layers")
        wa = self.act_weight.detach() if detach_weights else self.act_weight
        h = torch.baddbmm(proj, act.unsqueeze(0).expand(self.n_critics, *act.shape), wa)
        h = self._activate(h, 0, detach_weights, masks)
        last = len(self.weights) - 1
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if detach_weights:
                w, b = w.detach(), b.detach()
            h = torch.baddbmm(b, h, w)
            if k < last:
                h = self._activate(h, k + 1, detach_weights, masks)
        return h.squeeze(-1).float()  # Q in fp32 whatever the matmuls ran in: targets and losses stay fp32

    def _activate(
        self, h: torch.Tensor, layer: int, detach_weights: bool, masks: list[torch.Tensor] | None
    ) -> torch.Tensor:
        if masks is not None:
            h = h * masks[layer]
        if self.layer_norm:
            g, s = self.ln_scales[layer], self.ln_shifts[layer]
            if detach_weights:
                g, s = g.detach(), s.detach()
            h = nnf.layer_norm(h, h.shape[-1:]) * g + s
        return nnf.relu(h)

    def forward(
        self,
        obs: torch.Tensor,
        act: torch.Tensor,
        detach_weights: bool = False,
        masks: list[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Q values of shape (n_critics, batch).

        ``detach_weights`` evaluates the critics as constants of the graph: gradients reach the action (for the
        policy loss) but not the critic parameters, so one backward pass can serve all three SAC losses.
        """
        return self.from_projection(self.project_obs(obs, detach_weights), act, detach_weights, masks)
