"""The training run's configuration (the learner's side), and the run's config hash.

The robot's own settings (buses, safety, reward weights, episode length) live in
:class:`minitaur_hil.config.RobotConfig`; this model holds what only the learner needs. The run's config hash
covers both, so a collector whose robot file differs from the learner's is refused at the handshake.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_serializer

from minitaur_hil.config import RobotConfig
from minitaur_hil.rl.config import SEED_MAX, SACConfig, canonical_hash, describe_errors


class TrainConfigError(ValueError):
    pass


class TrainConfig(BaseModel):
    """Settings of a training run. Defaults reproduce the paper (160k steps, SAC paper settings)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = Field(
        default=0, ge=0, le=SEED_MAX, description="seeds the agent, the replay sampling and the emulator"
    )
    total_steps: int = Field(default=160_000, ge=1, description="control steps to collect in the whole run")
    reward_scale: float = Field(
        default=1.0, gt=0.0, le=10_000.0, description="multiplies every reward before it enters the replay"
    )
    mocap_max_gap_s: float = Field(
        default=0.05,
        gt=0.0,
        le=1.0,
        description="longest gap between two mocap samples bridged by interpolation, s",
    )
    checkpoint_keep_every: int = Field(
        default=50, ge=1, description="keep a numbered checkpoint every N episodes (latest is always kept)"
    )
    policy_snapshot_steps: int = Field(
        default=10_000,
        ge=0,
        description="also keep the exported policy as policy/steps_NNNNNNN.npz each time the collected steps "
        "pass a multiple of this (the learning curve of `evaluate --checkpoints`); 0 = never",
    )
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    precision: Literal["auto", "fp32", "bf16"] = Field(
        default="fp32",
        description="the learner's matmuls: bf16 (autocast; weights, optimiser, targets, log-probabilities, "
        "losses and alpha stay fp32), fp32, or auto (bf16 where native: a CPU with avx512_bf16 or amx_bf16, a "
        "GPU with bf16; fp32 elsewhere). README 'Training speed' has the measured speed and learning figures",
    )
    torch_threads: int | None = Field(
        default=None,
        ge=1,
        le=256,
        description="CPU threads of the learner (2 or more: the update's two halves run side by side, rl.cpu_tuning.learner_threads)",
    )
    learner_timeout_s: float = Field(
        default=120.0,
        gt=0.0,
        le=86_400.0,
        description="the longest the overlapped learner process may show no progress (a gradient step, a "
        "stored episode, an answer) while train waits on it, s; past it the learner is taken for hung, killed, "
        "and train exits 1, resumable. Its start (importing torch, rebuilding the replay) gets at least 300 s",
    )
    tensorboard: bool = Field(
        default=True,
        description="also write TensorBoard event files to RUN/tensorboard/ when the tensorboard package is "
        "installed (pip install 'minitaur-hil[tensorboard]'); metrics.csv is written either way",
    )
    sac: SACConfig = Field(
        default_factory=SACConfig,
        description="the [sac] table: overrides of minitaur_hil.rl.config.SACConfig's paper defaults",
    )

    @field_serializer("sac")
    def _sac_as_written(self, sac: SACConfig) -> dict[str, Any]:
        # Only the fields the [sac] table gave: config.toml reads as the user wrote it, and the run's hash does
        # not change when a SAC default does not.
        return sac.overrides()

    def sac_config(self) -> SACConfig:
        return self.sac


def load_train_config(path: Path | None, **overrides: Any) -> TrainConfig:
    data: dict[str, Any] = {}
    if path is not None:
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise TrainConfigError(f"{path}: {exc}") from exc
        except UnicodeDecodeError as exc:
            raise TrainConfigError(
                f"{path}: not UTF-8 text (byte {exc.start}): save it as UTF-8 TOML"
            ) from exc
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        cfg = TrainConfig(**data)
    except ValidationError as exc:
        raise TrainConfigError(f"{path or '<train config>'}: {describe_errors(exc)}") from exc
    return cfg


# Settings that may change between a run and its resume without changing what is learned.
NOT_HASHED = frozenset(
    {
        "total_steps",
        "torch_threads",
        "device",
        "precision",
        "policy_snapshot_steps",
        "learner_timeout_s",
        "tensorboard",
    }
)


def run_config_hash(robot: RobotConfig, train: TrainConfig) -> str:
    """The run's identity: robot and training settings as canonical JSON, less :data:`NOT_HASHED`."""
    return canonical_hash(
        {
            "robot": robot.model_dump(mode="json"),
            "train": train.model_dump(mode="json", exclude=set(NOT_HASHED)),
        }
    )
