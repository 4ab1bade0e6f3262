"""Policies the collector runs while training, in numpy (no torch on the robot side).

SAC explores by sampling its squashed Gaussian, so the collector runs
:meth:`minitaur_hil.rl.numpy_policy.NumpyPolicy.sample`, not only its deterministic ``tanh(mean)``: the one
loader and forward pass of an exported policy, here with the policy version the episode records.
"""

from __future__ import annotations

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
    """The exported SAC actor (:class:`NumpyPolicy`): ``tanh(mean + std * noise)``, or ``tanh(mean)`` when
    deterministic, for one policy input at a time."""

    def __init__(
        self,
        policy: Mapping[str, np.ndarray] | Path,
        rng: np.random.Generator,
        version: int,
        deterministic: bool = False,
    ) -> None:
        """:param policy: the named arrays of ``rl.export.policy_arrays`` (as received over the link), or an
        exported policy file.
        :raises ValueError: for arrays or a file that are not a policy with a log-std head."""
        self.policy = (
            NumpyPolicy.load(policy) if isinstance(policy, Path) else NumpyPolicy.from_arrays(policy)
        )
        if not self.policy.can_sample:
            raise ValueError("the policy has no log_std head: SAC's exploration cannot sample it")
        self.meta = self.policy.meta
        self.log_std_range = self.policy.log_std_range
        self.obs_dim = self.policy.obs_dim
        self.act_dim = self.policy.act_dim
        self.config_hash = str(self.meta.get("config_hash", ""))
        self.rng = rng
        self.version = version
        self.deterministic = deterministic

    def __call__(self, policy_input: npt.NDArray[np.float64]) -> F32:
        x = np.asarray(policy_input, dtype=np.float64)
        if x.shape != (self.obs_dim,):
            raise ValueError(f"policy input has shape {x.shape}, expected ({self.obs_dim},)")
        out: F32 = self.policy(x) if self.deterministic else self.policy.sample(x, self.rng)
        return out
