"""The collector's numpy policies match the torch actor they were exported from."""

from __future__ import annotations

import numpy as np
import torch

from minitaur_hil.rl.export import policy_arrays
from minitaur_hil.rl.sac import SACAgent
from minitaur_hil.system.policies import GaussianNumpyPolicy, UniformRandomPolicy


class FixedNoise:
    def __init__(self, eps: np.ndarray) -> None:
        self.eps = eps

    def standard_normal(self, n: int) -> np.ndarray:
        assert n == len(self.eps)
        return self.eps


def test_gaussian_policy_matches_the_torch_actor() -> None:
    agent = SACAgent(112, 8, seed=3)
    with torch.no_grad():  # make the heads non-trivial so a mix-up of mean and log_std would show
        agent.actor.log_std.bias.uniform_(-1.5, 0.5)
    arrays = policy_arrays(agent, {"dim": 112}, {"dim": 8}, "h")
    rng = np.random.default_rng(0)
    obs = rng.standard_normal(112)
    eps = rng.standard_normal(8)
    x = torch.as_tensor(obs, dtype=torch.float32)[None]
    with torch.no_grad():
        mean, log_std = agent.actor(x)
        expected = torch.tanh(mean + log_std.exp() * torch.as_tensor(eps, dtype=torch.float32)).numpy()[0]
    sampled = GaussianNumpyPolicy(arrays, FixedNoise(eps), version=1)(obs)  # type: ignore[arg-type]
    np.testing.assert_allclose(sampled, expected, atol=1e-5)
    deterministic = GaussianNumpyPolicy(arrays, rng, version=1, deterministic=True)(obs)
    np.testing.assert_allclose(deterministic, agent.act(obs, deterministic=True), atol=1e-5)
    assert GaussianNumpyPolicy(arrays, rng, version=7).version == 7


def test_gaussian_policy_explores_and_uniform_covers_the_box() -> None:
    agent = SACAgent(112, 8, seed=1)
    policy = GaussianNumpyPolicy(
        policy_arrays(agent, {"dim": 112}, {"dim": 8}, "h"), np.random.default_rng(5), 1
    )
    obs = np.zeros(112)
    actions = np.array([policy(obs) for _ in range(200)])
    assert np.all(np.abs(actions) < 1.0) and actions.std(axis=0).min() > 0.05
    uniform_policy = UniformRandomPolicy(8, np.random.default_rng(2))
    uniform = np.array([uniform_policy(obs) for _ in range(2000)])
    assert np.all(np.abs(uniform) <= 1.0)
    assert uniform.min(axis=0).max() < -0.95 and uniform.max(axis=0).min() > 0.95
