"""One collected episode as it travels from the collector to the learner (in-process or over ZeroMQ).

The collector does not compute rewards: the reward needs the robot's forward progress from motion capture,
joined by timestamp on the learner. So an episode carries the control steps (time, policy input, the raw
12-d observation, action) and the mocap samples that arrived during it, each on the common clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from minitaur_hil.system.wire import PROTOCOL_VERSION, WireError, require

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
B = npt.NDArray[np.bool_]


@dataclass
class MocapTrack:
    """The base body's mocap samples of one episode, on the common clock (seconds), Z-up world, metres."""

    t: F64
    pos: F64  # (M, 3)
    tracked: B

    @classmethod
    def empty(cls) -> MocapTrack:
        return cls(np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=bool))

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class Episode:
    """A control episode of T steps: T+1 observations (the last one is s_T), T actions.

    ``terminated`` means the episode ended in a terminal MDP state (a fall: ``ReasonCode.terminal``), so the
    learner does not bootstrap; ``truncated`` means it was cut short (the time limit, or a trip that says
    nothing about the state: a lost sensor, the operator), so the learner bootstraps from s_T.
    """

    collector_id: str
    seq: int  # per-collector sequence number: the learner drops duplicates by (collector_id, seq)
    index: int  # the collector's episode counter
    policy_version: int
    policy_age_s: float
    t: F64  # (T+1,) step times on the common clock
    policy_input: F32  # (T+1, D) the policy's input at each step (112-d history by default)
    observation: F32  # (T+1, 12) motor angles, roll, pitch, roll rate, pitch rate
    action: F32  # (T, 8) in [-1, 1]
    terminated: bool
    truncated: bool
    end_reason: str
    mocap: MocapTrack = field(default_factory=MocapTrack.empty)
    mocap_body: str = ""  # the robot's rigid body (robot file mocap.body), to find streamed poses
    safety_events: list[dict[str, Any]] = field(default_factory=list)
    stats: dict[str, float] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.action.shape[0])

    def validate(self) -> None:
        """Raise :class:`WireError` if the arrays do not have consistent shapes and finite times."""
        n = self.steps
        if self.t.shape != (n + 1,):
            raise WireError(f"episode t has shape {self.t.shape}, expected ({n + 1},)")
        if self.policy_input.ndim != 2 or self.policy_input.shape[0] != n + 1:
            raise WireError(
                f"episode policy_input has shape {self.policy_input.shape}, expected ({n + 1}, D)"
            )
        if self.observation.ndim != 2 or self.observation.shape[0] != n + 1:
            raise WireError(f"episode observation has shape {self.observation.shape}, expected ({n + 1}, 12)")
        if self.action.ndim != 2:
            raise WireError(f"episode action has shape {self.action.shape}, expected (T, A)")
        m = len(self.mocap.t)
        if self.mocap.pos.shape != (m, 3) or self.mocap.tracked.shape != (m,):
            raise WireError("episode mocap arrays have inconsistent shapes")
        if n > 0 and not np.all(np.isfinite(self.t)):
            raise WireError("episode step times must be finite")
        if self.terminated and self.truncated:
            raise WireError("an episode is terminated or truncated, not both")

    def to_envelope(self, cfg_hash: str) -> dict[str, Any]:
        return {
            "v": PROTOCOL_VERSION,
            "kind": "episode",
            "cfg_hash": cfg_hash,
            "collector_id": self.collector_id,
            "seq": self.seq,
            "index": self.index,
            "policy_version": self.policy_version,
            "policy_age_s": float(self.policy_age_s),
            "t": self.t.astype(np.float64),
            "policy_input": self.policy_input.astype(np.float32),
            "observation": self.observation.astype(np.float32),
            "action": self.action.astype(np.float32),
            "terminated": bool(self.terminated),
            "truncated": bool(self.truncated),
            "end_reason": self.end_reason,
            "mocap_t": self.mocap.t.astype(np.float64),
            "mocap_pos": self.mocap.pos.astype(np.float64),
            "mocap_tracked": self.mocap.tracked.astype(bool),
            "mocap_body": self.mocap_body,
            "safety_events": self.safety_events,
            "stats": {k: float(v) for k, v in self.stats.items()},
        }

    @classmethod
    def from_envelope(cls, env: dict[str, Any]) -> Episode:
        if require(env, "kind", str) != "episode":
            raise WireError(f"expected an episode envelope, got kind {env.get('kind')!r}")
        ep = cls(
            collector_id=require(env, "collector_id", str),
            seq=require(env, "seq", int),
            index=require(env, "index", int),
            policy_version=require(env, "policy_version", int),
            policy_age_s=float(require(env, "policy_age_s", (int, float))),
            t=require(env, "t", np.ndarray).astype(np.float64),
            policy_input=require(env, "policy_input", np.ndarray).astype(np.float32),
            observation=require(env, "observation", np.ndarray).astype(np.float32),
            action=require(env, "action", np.ndarray).astype(np.float32),
            terminated=require(env, "terminated", bool),
            truncated=require(env, "truncated", bool),
            end_reason=require(env, "end_reason", str),
            mocap=MocapTrack(
                t=require(env, "mocap_t", np.ndarray).astype(np.float64),
                pos=require(env, "mocap_pos", np.ndarray).astype(np.float64),
                tracked=require(env, "mocap_tracked", np.ndarray).astype(bool),
            ),
            mocap_body=str(env.get("mocap_body", "")),
            safety_events=list(require(env, "safety_events", list)),
            stats={str(k): float(v) for k, v in require(env, "stats", dict).items()},
        )
        ep.validate()
        return ep
