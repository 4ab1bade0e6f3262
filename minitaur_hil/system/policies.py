"""Policies the collector runs while training, in numpy (no torch on the robot side).

SAC explores by sampling its squashed Gaussian, so the collector needs the stochastic policy, not only the
deterministic ``tanh(mean)`` of :class:`minitaur_hil.rl.numpy_policy.NumpyPolicy`. Both read the same
exported file; this one also reads the log-std head.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt

from minitaur_hil.rl.numpy_policy import NumpyPolicy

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
        self,
        policy: Mapping[str, np.ndarray] | Path,
        rng: np.random.Generator,
        version: int,
        deterministic: bool = False,
    ) -> None:
        """:param policy: the named arrays of ``rl.export.policy_arrays`` (as received over the link), or an
        exported policy file."""
        if isinstance(policy, Path):
            with np.load(policy, allow_pickle=False) as z:
                policy = {name: z[name] for name in z.files}
        # NumpyPolicy validates the format and that the layers chain; the log-std head is read here.
        NumpyPolicy.from_arrays(policy)
        meta = json.loads(bytes(np.asarray(policy["meta"], dtype=np.uint8)).decode())
        n = len(meta["hidden_sizes"])

        def layer(name: str) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
            return policy[f"{name}.weight"].astype(np.float64).T.copy(), policy[f"{name}.bias"].astype(
                np.float64
            )

        self._trunk = [layer(f"trunk.{k}") for k in range(n)]
        self._mean = layer("mean")
        self._log_std = layer("log_std")
        if self._log_std[0].shape != self._mean[0].shape:
            raise ValueError("policy log_std head does not match its mean head")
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
