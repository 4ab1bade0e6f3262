"""The learner on cuda: updates, checkpoints and the exported policy. Runs wherever a CUDA device is present
(the GPU machines of the training benchmarks) and is skipped with the reason everywhere else."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from minitaur_hil.rl.checkpoint import load_checkpoint, save_checkpoint
from minitaur_hil.rl.config import SACConfig
from minitaur_hil.rl.export import export_policy
from minitaur_hil.rl.numpy_policy import NumpyPolicy
from minitaur_hil.rl.replay import Batch
from minitaur_hil.rl.sac import SACAgent, resolve_device

needs_cuda = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device here: the cuda learner path runs only where one is"
)
OBS, ACT, N = 112, 8, 64


def batch(seed: int) -> Batch:
    rng = np.random.default_rng(seed)
    return Batch(
        rng.normal(size=(N, OBS)).astype(np.float32),
        rng.uniform(-1, 1, (N, ACT)).astype(np.float32),
        rng.normal(size=N).astype(np.float32),
        rng.normal(size=(N, OBS)).astype(np.float32),
        np.zeros(N, np.float32),
        np.zeros(N, np.float32),
    )


def test_auto_device_is_cpu_without_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")


@needs_cuda
def test_cuda_agent_updates_on_the_device_and_acts_in_numpy() -> None:
    assert resolve_device("auto").type == "cuda"
    agent = SACAgent(OBS, ACT, SACConfig(batch_size=N), device="cuda", seed=0, split_update=True)
    assert not agent.split_update  # the halves would only queue kernels on one stream
    assert all(p.device.type == "cuda" for p in agent.actor.parameters())
    assert all(p.device.type == "cuda" for p in agent.critic_target.parameters())
    before = [p.detach().clone() for p in agent.critic.parameters()]
    for i in range(5):
        metrics = agent.update(batch(i))
    assert all(math.isfinite(v) for v in metrics.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.critic.parameters(), strict=True))
    action = agent.act(batch(9).obs)
    assert isinstance(action, np.ndarray) and action.dtype == np.float32 and action.shape == (N, ACT)
    assert np.all(np.abs(action) < 1)


@needs_cuda
def test_cuda_checkpoint_resumes_the_same_updates(tmp_path: Path) -> None:
    cfg = SACConfig(batch_size=N)
    agent = SACAgent(OBS, ACT, cfg, device="cuda", seed=1)
    for i in range(3):
        agent.update(batch(i))
    path = save_checkpoint(tmp_path / "latest.pt", agent, counters={"updates": 3})
    resumed = SACAgent(OBS, ACT, cfg, device="cuda", seed=99)
    info = load_checkpoint(path, resumed)
    assert info.counters["updates"] == 3 and resumed.num_updates == 3
    expected, got = agent.update(batch(3)), resumed.update(batch(3))
    for key in ("critic_loss", "actor_loss", "alpha", "entropy", "q1"):
        assert got[key] == pytest.approx(expected[key], rel=1e-5, abs=1e-6), key
    for a, b in zip(agent.actor.parameters(), resumed.actor.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@needs_cuda
def test_policy_exported_from_cuda_runs_in_numpy_like_the_agent(tmp_path: Path) -> None:
    agent = SACAgent(OBS, ACT, SACConfig(batch_size=N), device="cuda", seed=2)
    for i in range(3):
        agent.update(batch(i))
    path = export_policy(agent, tmp_path / "policy.npz", {}, {}, agent.cfg.config_hash())
    obs = np.random.default_rng(5).normal(scale=3.0, size=(200, OBS)).astype(np.float32)
    np.testing.assert_allclose(NumpyPolicy.load(path)(obs), agent.act(obs, deterministic=True), atol=1e-5)
