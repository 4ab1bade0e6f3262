"""Policy export: npz without pickle, numpy forward within 1e-5 of torch, no torch import on the robot side."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from minitaur_hil.rl.config import SACConfig
from minitaur_hil.rl.export import export_policy, policy_arrays
from minitaur_hil.rl.numpy_policy import NumpyPolicy
from minitaur_hil.rl.replay import Batch
from minitaur_hil.rl.sac import SACAgent


def trained_agent() -> SACAgent:
    agent = SACAgent(112, 8, SACConfig(), seed=0)
    rng = np.random.default_rng(0)
    for _ in range(3):
        n = 64
        agent.update(
            Batch(
                rng.normal(size=(n, 112)).astype(np.float32),
                rng.uniform(-1, 1, (n, 8)).astype(np.float32),
                rng.normal(size=n).astype(np.float32),
                rng.normal(size=(n, 112)).astype(np.float32),
                np.zeros(n, np.float32),
                np.zeros(n, np.float32),
            )
        )
    return agent


def test_numpy_matches_torch(tmp_path: Path) -> None:
    agent = trained_agent()
    spec = {"names": [f"x{i}" for i in range(112)], "history": 5}
    aspec = {"low": [-0.5] * 8, "high": [1.5] * 8}
    path = export_policy(agent, tmp_path / "policy.npz", spec, aspec, agent.cfg.config_hash())
    policy = NumpyPolicy.load(path)
    obs = np.random.default_rng(1).normal(scale=3.0, size=(500, 112)).astype(np.float32)
    expected = agent.act(obs, deterministic=True)
    np.testing.assert_allclose(policy(obs), expected, atol=1e-5, rtol=0)
    np.testing.assert_allclose(policy(obs[3]), expected[3], atol=1e-5, rtol=0)
    np.testing.assert_allclose(policy.env_action(obs[:5]), -0.5 + (expected[:5] + 1.0), atol=1e-5)
    assert policy.config_hash == agent.cfg.config_hash()
    assert policy.obs_spec == {"dim": 112, **spec} and policy.action_spec["dim"] == 8
    with np.load(path, allow_pickle=False) as z:  # plain arrays only
        assert all(z[k].dtype != object for k in z.files)
    n_params = sum(p.numel() for p in agent.actor.parameters())
    assert path.stat().st_size < 4 * n_params + 16_000  # the float32 weights and little else
    with pytest.raises(ValueError, match="size 112"):
        policy(np.zeros(12))


def test_rejects_foreign_file(tmp_path: Path) -> None:
    bad = tmp_path / "x.npz"
    np.savez(bad, meta=np.frombuffer(b'{"format": "other"}', dtype=np.uint8))
    with pytest.raises(ValueError, match="not a"):
        NumpyPolicy.load(bad)


def test_numpy_policy_does_not_import_torch(tmp_path: Path) -> None:
    agent = trained_agent()
    path = export_policy(agent, tmp_path / "p.npz", {}, {}, "abc")
    code = (
        "import sys; from minitaur_hil.rl.numpy_policy import NumpyPolicy; import numpy as np; "
        f"p = NumpyPolicy.load({str(path)!r}); print(p(np.zeros(112)).shape); "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "(8,)"


def test_arrays_round_trip_as_raw_bytes() -> None:
    # What the learner would publish over the link: raw little-endian bytes plus dtype and shape.
    agent = trained_agent()
    arrays = policy_arrays(agent, {}, {}, "h")
    wire = {k: (v.dtype.str, v.shape, v.tobytes()) for k, v in arrays.items()}
    received = {k: np.frombuffer(b, dtype=np.dtype(d)).reshape(s) for k, (d, s, b) in wire.items()}
    obs = np.random.default_rng(2).normal(size=(20, 112)).astype(np.float32)
    np.testing.assert_allclose(
        NumpyPolicy.from_arrays(received)(obs), agent.act(obs, True), atol=1e-5, rtol=0
    )
