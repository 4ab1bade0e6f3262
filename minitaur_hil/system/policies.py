"""Policies the collector runs while training, in numpy (no torch on the robot side).

SAC explores by sampling its squashed Gaussian, so the collector needs the stochastic policy, not only the
deterministic ``tanh(mean)`` of :class:`minitaur_hil.rl.numpy_policy.NumpyPolicy`. Both read the same
exported file; this one also reads the log-std head.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]


class CollectorPolicy(Protocol):
    version: int

    def __call__(self, policy_input: npt.NDArray[np.float64]) -> F32: ...


class UniformRandomPolicy:
    """Uniform actions in [-1, 1]^dim (the learning-starts phase of SAC)."""

    def __init__(self, act_dim: int, rng: np.random.Generator, version: int = 0) -> None:
        self.act_dim = act_dim
        self.rng = rng
        self.version = version

    def __call__(self, policy_input: npt.NDArray[np.float64]) -> F32:
        return self.rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)


class GaussianNumpyPolicy:
    """The exported SAC actor: ``tanh(mean + std * noise)``, or ``tanh(mean)`` when deterministic."""

    def __init__(
        self, npz: bytes | Path, rng: np.random.Generator, version: int, deterministic: bool = False
    ) -> None:
        source = io.BytesIO(npz) if isinstance(npz, bytes) else npz
        with np.load(source, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            if meta.get("format") != "minitaur-hil-policy":
                raise ValueError("not a minitaur-hil policy file")
            n = len(meta["hidden_sizes"])
            self._trunk = [
                (z[f"trunk.{k}.weight"].astype(np.float64).T.copy(), z[f"trunk.{k}.bias"].astype(np.float64))
                for k in range(n)
            ]
            self._mean = (z["mean.weight"].astype(np.float64).T.copy(), z["mean.bias"].astype(np.float64))
            self._log_std = (
                z["log_std.weight"].astype(np.float64).T.copy(),
                z["log_std.bias"].astype(np.float64),
            )
        self.meta = meta
        self.log_std_range = tuple(meta.get("log_std_range", (-20.0, 2.0)))
        self.obs_dim = int(meta["obs_spec"]["dim"])
        self.act_dim = int(meta["action_spec"]["dim"])
        self.config_hash = str(meta.get("config_hash", ""))
        self.rng = rng
        self.version = version
        self.deterministic = deterministic

    def __call__(self, policy_input: npt.NDArray[np.float64]) -> F32:
        x = np.asarray(policy_input, dtype=np.float64)
        if x.shape != (self.obs_dim,):
            raise ValueError(f"policy input has shape {x.shape}, expected ({self.obs_dim},)")
        for w, b in self._trunk:
            x = np.maximum(x @ w + b, 0.0)
        mean = x @ self._mean[0] + self._mean[1]
        if self.deterministic:
            out: F32 = np.tanh(mean).astype(np.float32)
            return out
        log_std = np.clip(x @ self._log_std[0] + self._log_std[1], *self.log_std_range)
        noise = self.rng.standard_normal(self.act_dim)
        sampled: F32 = np.tanh(mean + np.exp(log_std) * noise).astype(np.float32)
        return sampled
