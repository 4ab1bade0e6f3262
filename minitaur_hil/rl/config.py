"""The one configuration of the SAC learner, with the paper's settings as defaults.

Defaults follow Haarnoja et al. 2018 ("Learning to Walk via Deep Reinforcement Learning") and the paper-era
softlearning code (``rail-berkeley/softlearning`` @00a8b74): 2x256 MLPs, Adam 3e-4 for policy, critics and
temperature, gamma 0.99, tau 0.005, batch 256, target entropy -|A|, alpha = exp(beta) with beta = 0 at start.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

AlphaLoss = Literal["log_alpha", "alpha"]


def describe_errors(exc: ValidationError) -> str:
    """A pydantic error as ``field: message`` per problem, "unknown field" for a name that is not a setting."""

    def message(error: Any) -> str:
        if error["type"] == "extra_forbidden":
            return "unknown field (a typo?)"
        return str(error["msg"]).removeprefix("Value error, ")

    return "; ".join(
        f"{'.'.join(str(p) for p in e['loc'])}: {message(e)}" if e["loc"] else message(e)
        for e in exc.errors()
    )


def canonical_hash(data: Any) -> str:
    """sha256 (hex, 16 chars) of ``data`` as canonical JSON (sorted keys, no spaces): the one config hash of
    the package (SAC, robot and run configs). Here because ``rl/`` imports nothing else of ours."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


#: The largest seed a run accepts: numpy's legacy and torch's generators and gymnasium's resets all take it, and
#: every seed derived from it (``seed * 100 + i``, ``seed + 1_000_000``) stays far inside 64 bits.
SEED_MAX = 2**32 - 1


class SACConfig(BaseModel):
    """Hyperparameters of soft actor-critic with automatic temperature (Algorithm 1 of the paper).

    A frozen pydantic model like every configuration of the package (unknown fields are an error). Every field
    is a plain JSON value so the config can be hashed, stored in checkpoints and exported policies, and sent in
    link handshakes. An invalid value raises ``ValueError`` (pydantic's ``ValidationError``).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the policy and of each of the two Q networks (ReLU)."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak coefficient of the target critics, applied after every gradient step (as SB3 and softlearning
    do; Algorithm 1 prints it once per iteration)."""
    batch_size: int = 256
    """Transitions per gradient step."""
    actor_lr: float = 3e-4
    """Adam learning rate of the policy."""
    critic_lr: float = 3e-4
    """Adam learning rate of both Q networks."""
    alpha_lr: float = 3e-4
    """Adam learning rate of beta = log alpha."""
    adam_eps: float = 1e-8
    """Adam epsilon (torch and SB3 default)."""
    init_log_alpha: float = 0.0
    """Initial beta = log alpha (alpha_0 = 1 as in the paper-era code)."""
    target_entropy: float | None = None
    """Minimum expected entropy H; None means -|A| (the paper's rule: -8 for the Minitaur)."""
    alpha_loss: AlphaLoss = "log_alpha"
    """Temperature objective. "log_alpha": -beta * stopgrad(log pi + H), the paper-era code and SB3 (gradient
    -E[log pi + H] in beta). "alpha": -alpha * stopgrad(log pi + H), the paper's printed J(alpha) (gradient
    carries an extra factor alpha). Same fixed point."""
    log_std_min: float = -20.0
    """Lower clamp of the policy's log standard deviation (SB3)."""
    log_std_max: float = 2.0
    """Upper clamp of the policy's log standard deviation (SB3)."""
    utd_ratio: int = 1
    """Gradient steps per environment step (update-to-data ratio)."""
    actor_update_interval: int = 1
    """Update the policy and temperature on every k-th gradient step only (1 = every step; DroQ runs use the
    UTD ratio here so the actor is updated once per environment step)."""
    critic_dropout: float = 0.0
    """Dropout rate in the critics (DroQ: 0.01). Used together with critic_layer_norm."""
    critic_layer_norm: bool = False
    """Layer normalisation after each hidden linear layer of the critics (DroQ: True)."""
    learning_starts: int = 1000
    """Environment steps of uniform random actions before the first update (paper-era code: 1000)."""
    replay_capacity: int = 1_000_000
    """Transitions kept in the replay buffer."""
    extra: dict[str, Any] = Field(default_factory=dict)
    """Free-form JSON-able notes (e.g. the environment id); part of the hash."""

    @field_validator("hidden_sizes")
    @classmethod
    def _positive_widths(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if not value or any(h <= 0 for h in value):
            raise ValueError(f"hidden_sizes must be positive widths, got {value}")
        return value

    @model_validator(mode="after")
    def _ranges(self) -> SACConfig:
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.batch_size <= 0 or self.utd_ratio <= 0 or self.actor_update_interval <= 0:
            raise ValueError("batch_size, utd_ratio and actor_update_interval must be >= 1")
        if not 0.0 <= self.critic_dropout < 1.0:
            raise ValueError(f"critic_dropout must be in [0, 1), got {self.critic_dropout}")
        if self.log_std_min >= self.log_std_max:
            raise ValueError("log_std_min must be below log_std_max")
        if self.learning_starts < 0 or self.replay_capacity <= 0:
            raise ValueError("learning_starts must be >= 0 and replay_capacity >= 1")
        return self

    @classmethod
    def droq(cls, utd_ratio: int = 20, **overrides: Any) -> SACConfig:
        """DroQ-style critics for high update-to-data runs (Smith et al. 2022): dropout 0.01 + layer norm."""
        base: dict[str, Any] = {
            "critic_dropout": 0.01,
            "critic_layer_norm": True,
            "utd_ratio": utd_ratio,
            "actor_update_interval": utd_ratio,
        }
        base.update(overrides)
        return cls(**base)

    def __hash__(self) -> int:
        # The generated hash would fail on the ``extra`` dict; hash the canonical JSON instead.
        return hash(self.config_hash())

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SACConfig) and self.to_dict() == other.to_dict()

    def resolved_target_entropy(self, act_dim: int) -> float:
        """The entropy target H in nats: the configured value or -|A|."""
        return float(-act_dim) if self.target_entropy is None else float(self.target_entropy)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (tuples become lists)."""
        return self.model_dump(mode="json")

    def overrides(self) -> dict[str, Any]:
        """The fields given when this config was made (JSON-able): what a run's ``[sac]`` table said."""
        return self.model_dump(mode="json", exclude_unset=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SACConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error so typos do not pass silently.

        :raises ValueError: naming each bad or unknown field.
        """
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ValueError(describe_errors(exc)) from exc

    def config_hash(self) -> str:
        """sha256 (hex, 16 chars) of the canonical JSON of this config (:func:`canonical_hash`)."""
        return canonical_hash(self.to_dict())
