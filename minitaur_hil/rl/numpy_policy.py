"""The exported policy in numpy, for the robot's computer (no torch here, by design).

Reads files written by :func:`minitaur_hil.rl.export.export_policy`: tanh(mean(obs)) through the exported
ReLU MLP, computed in float64 so it agrees with torch's float32 forward to ~1e-6, and SAC's exploration
sample tanh(mean + exp(log_std) * noise) from the log-std head (:meth:`NumpyPolicy.sample`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

POLICY_FORMAT = "minitaur-hil-policy"
POLICY_FORMAT_VERSION = 1


def _head(layer: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A layer in the float64 ``x @ w + b`` form (torch stores ``w`` as (out, in))."""
    return layer[0].astype(np.float64).T.copy(), layer[1].astype(np.float64)


class NumpyPolicy:
    """A loaded policy: ``policy(obs) -> action`` in [-1, 1]^act_dim (deterministic), ``policy.sample(obs,
    rng)`` for SAC's exploration."""

    def __init__(
        self,
        layers: list[tuple[np.ndarray, np.ndarray]],
        mean: tuple[np.ndarray, np.ndarray],
        meta: dict[str, Any],
        log_std: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self._layers = [_head(layer) for layer in layers]
        self._mean = _head(mean)
        self._log_std = _head(log_std) if log_std is not None else None
        low, high = meta.get("log_std_range", (-20.0, 2.0))
        self.log_std_range: tuple[float, float] = (float(low), float(high))
        self.meta = meta
        self.obs_dim = int(meta["obs_spec"]["dim"])
        self.act_dim = int(meta["action_spec"]["dim"])
        spec = meta["action_spec"]
        self._low = np.asarray(spec["low"], dtype=np.float64) if "low" in spec else None
        self._high = np.asarray(spec["high"], dtype=np.float64) if "high" in spec else None

    @property
    def obs_spec(self) -> dict[str, Any]:
        spec: dict[str, Any] = self.meta["obs_spec"]
        return spec

    @property
    def action_spec(self) -> dict[str, Any]:
        spec: dict[str, Any] = self.meta["action_spec"]
        return spec

    @property
    def can_sample(self) -> bool:
        """Whether the file has the log-std head :meth:`sample` needs (every exported file has)."""
        return self._log_std is not None

    @property
    def config_hash(self) -> str:
        return str(self.meta["config_hash"])

    @classmethod
    def load(cls, path: str | Path) -> NumpyPolicy:
        """Load an exported policy file.

        :raises ValueError: for a file that is not a readable policy (truncated, not a zip, another format or
            version, a malformed ``meta``, inconsistent layer shapes); the message names the file.
        :raises FileNotFoundError: when there is no file.
        """
        import zipfile

        try:
            with np.load(Path(path), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path}: not a readable policy file ({exc})") from exc
        try:
            return cls.from_arrays(arrays)
        except (KeyError, ValueError, TypeError, AttributeError, UnicodeDecodeError, IndexError) as exc:
            raise ValueError(f"{path}: {exc!r}") from exc

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> NumpyPolicy:
        """Build from the named arrays of ``rl.export.policy_arrays`` (e.g. received over the link)."""
        meta = json.loads(bytes(np.asarray(arrays["meta"], dtype=np.uint8)).decode())
        if meta.get("format") != POLICY_FORMAT or meta.get("version") != POLICY_FORMAT_VERSION:
            raise ValueError(f"not a {POLICY_FORMAT} v{POLICY_FORMAT_VERSION} policy")
        n_hidden = len(meta["hidden_sizes"])
        layers = [(arrays[f"trunk.{k}.weight"], arrays[f"trunk.{k}.bias"]) for k in range(n_hidden)]
        mean = (arrays["mean.weight"], arrays["mean.bias"])
        width = int(meta["obs_spec"]["dim"])
        for w, b in [*layers, mean]:
            if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
                raise ValueError(f"layer shapes do not chain ({w.shape}, {b.shape}, input {width})")
            width = w.shape[0]
        if width != int(meta["action_spec"]["dim"]):
            raise ValueError(f"output size {width} != action dim {meta['action_spec']['dim']}")
        log_std = (arrays["log_std.weight"], arrays["log_std.bias"]) if "log_std.weight" in arrays else None
        if log_std is not None and (log_std[0].shape != mean[0].shape or log_std[1].shape != mean[1].shape):
            raise ValueError("policy log_std head does not match its mean head")
        return cls(layers, mean, meta, log_std)

    def _hidden(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float64)
        if x.shape[-1] != self.obs_dim:
            raise ValueError(f"expected observation of size {self.obs_dim}, got shape {x.shape}")
        for w, b in self._layers:
            x = np.maximum(x @ w + b, 0.0)
        return x

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action(s) tanh(mean) for obs of shape (obs_dim,) or (n, obs_dim), as float32."""
        x = self._hidden(obs)
        out: np.ndarray = np.tanh(x @ self._mean[0] + self._mean[1]).astype(np.float32)
        return out

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One exploration action tanh(mean + exp(log_std) * noise) for obs of shape (obs_dim,), as float32,
        with log_std clipped to the exported ``log_std_range`` and the noise ``rng.standard_normal(act_dim)``.

        :raises ValueError: when the file has no log-std head.
        """
        if self._log_std is None:
            raise ValueError("this policy has no log_std head to sample with")
        x = self._hidden(obs)
        mean = x @ self._mean[0] + self._mean[1]
        log_std = np.clip(
            x @ self._log_std[0] + self._log_std[1], self.log_std_range[0], self.log_std_range[1]
        )
        noise = rng.standard_normal(self.act_dim)
        out: np.ndarray = np.tanh(mean + np.exp(log_std) * noise).astype(np.float32)
        return out

    def env_action(self, obs: np.ndarray) -> np.ndarray:
        """The action rescaled from [-1, 1] to the action spec's [low, high] (unchanged when none given)."""
        a = self(obs).astype(np.float64)
        if self._low is None or self._high is None:
            return a.astype(np.float32)
        scaled: np.ndarray = (self._low + 0.5 * (a + 1.0) * (self._high - self._low)).astype(np.float32)
        return scaled
