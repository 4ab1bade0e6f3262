"""One collected episode as it travels from the collector to the learner (in-process or over ZeroMQ).

The collector does not compute rewards: the reward needs the robot's forward progress from motion capture,
joined by timestamp on the learner. So an episode carries the control steps (time, policy input, the raw
12-d observation, action) and the mocap samples that arrived during it, each on the common clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TypeGuard

import numpy as np
import numpy.typing as npt

from minitaur_hil.robot.observation import ACT_DIM, INPUT_DIM, OBS_DIM
from minitaur_hil.system.spool import CollectorIdError, check_collector_id
from minitaur_hil.system.wire import PROTOCOL_VERSION, WireError, require

if TYPE_CHECKING:
    from minitaur_hil.config import RobotConfig

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
B = npt.NDArray[np.bool_]

# Actions are clipped to [-1, 1] by the control loop; float32 rounding is all the slack a real one needs.
ACTION_TOLERANCE = 1e-3
# The fastest mocap stream a collector may record (Vicon's ceiling), for the bound on an episode's samples.
MAX_MOCAP_HZ = 2000.0
# Besides the steps, an episode's mocap spans the enable, the stand-up ramp and the SafeStop: this much more.
MOCAP_SLACK_S = 60.0
MAX_TEXT = 256  # end reason, mocap body, stats names
MAX_EVENT_TEXT = 4096  # a safety event's message
MAX_STATS = 64
MAX_SAFETY_EVENTS = 256
_MAX_INT = 2**63 - 1
_ENVELOPE_OVERHEAD_BYTES = 1 << 20  # keys, scalars, stats and safety events
_STEP_BYTES = 8 + 4 * (INPUT_DIM + OBS_DIM + ACT_DIM)  # t, policy input, observation, action
_MOCAP_SAMPLE_BYTES = 8 + 24 + 1


@dataclass(frozen=True)
class EpisodeLimits:
    """What an episode from a collector may hold, from the robot's config (the collectors run the same file:
    the config hash says so). Anything beyond is refused before it is stored."""

    max_steps: int = 100_000
    max_mocap_samples: int = 10_000_000

    @classmethod
    def for_robot(cls, robot: RobotConfig) -> EpisodeLimits:
        steps = robot.episode.max_steps
        span_s = steps / robot.rates.policy_hz + robot.gains.stand_ramp_s + robot.safestop.damping_s
        return cls(steps, math.ceil(MAX_MOCAP_HZ * (span_s + MOCAP_SLACK_S)))

    @property
    def max_message_bytes(self) -> int:
        """The largest envelope of an episode within these limits (the link's ``zmq.MAXMSGSIZE``)."""
        return (
            _ENVELOPE_OVERHEAD_BYTES
            + (self.max_steps + 1) * _STEP_BYTES
            + self.max_mocap_samples * _MOCAP_SAMPLE_BYTES
        )


def _int(env: dict[str, Any], key: str) -> int:
    value = env.get(key)
    if type(value) is not int or not 0 <= value <= _MAX_INT:
        raise WireError(f"field {key!r} must be an integer in [0, 2**63), got {_shown(value)}")
    return value


def _is_number(value: object) -> TypeGuard[float]:
    """An int or a finite float (not a bool: True is no number of seconds)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _number(env: dict[str, Any], key: str) -> float:
    value = env.get(key)
    if not _is_number(value):
        raise WireError(f"field {key!r} must be a finite number, got {_shown(value)}")
    return float(value)


def _text(env: dict[str, Any], key: str, default: str | None = None, limit: int = MAX_TEXT) -> str:
    value = env.get(key, default)
    if not isinstance(value, str) or len(value) > limit:
        raise WireError(f"field {key!r} must be a string of at most {limit} characters, got {_shown(value)}")
    return value


def _shown(value: object) -> str:
    text = repr(value) if not isinstance(value, np.ndarray) else f"array {value.shape} {value.dtype}"
    return text if len(text) <= 60 else text[:57] + "..."


def _stats(env: dict[str, Any]) -> dict[str, float]:
    raw = require(env, "stats", dict)
    if len(raw) > MAX_STATS:
        raise WireError(f"episode stats hold {len(raw)} entries, at most {MAX_STATS}")
    out: dict[str, float] = {}
    for key, value in raw.items():
        if not isinstance(key, str) or len(key) > MAX_TEXT:
            raise WireError(f"episode stats name {_shown(key)} is not a short string")
        if not _is_number(value):
            raise WireError(f"episode stats {key!r} must be a finite number, got {_shown(value)}")
        out[key] = float(value)
    return out


def _safety_events(env: dict[str, Any]) -> list[dict[str, Any]]:
    raw = require(env, "safety_events", list)
    if len(raw) > MAX_SAFETY_EVENTS:
        raise WireError(f"episode has {len(raw)} safety events, at most {MAX_SAFETY_EVENTS}")
    for event in raw:
        if not isinstance(event, dict) or len(event) > MAX_STATS:
            raise WireError(f"a safety event must be a small map, got {_shown(event)}")
        for key, value in event.items():
            ok = value is None or type(value) in (bool, int, float)
            ok = ok or (isinstance(value, str) and len(value) <= MAX_EVENT_TEXT)
            if not isinstance(key, str) or len(key) > MAX_TEXT or not ok:
                raise WireError(f"safety event field {_shown(key)} = {_shown(value)} is not a plain value")
    return list(raw)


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
    observation: F32  # (T+1, 12) in robot.observation.OBS_NAMES order: roll, pitch, their rates, motors 0-7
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

    def validate(self, limits: EpisodeLimits | None = None) -> None:
        """Raise :class:`WireError` if the arrays do not have consistent shapes, finite times, observations
        and actions, actions in [-1, 1], or (with ``limits``) more steps or mocap samples than allowed."""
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
        if limits is not None and n > limits.max_steps:
            raise WireError(f"episode of {n} steps; this robot's episodes have at most {limits.max_steps}")
        if limits is not None and m > limits.max_mocap_samples:
            raise WireError(f"episode of {m} mocap samples, at most {limits.max_mocap_samples}")
        if n > 0 and not np.all(np.isfinite(self.t)):
            raise WireError("episode step times must be finite")
        for name in ("policy_input", "observation", "action"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise WireError(f"episode {name} holds non-finite values")
        if self.action.size and float(np.max(np.abs(self.action))) > 1.0 + ACTION_TOLERANCE:
            raise WireError(f"episode actions reach {float(np.max(np.abs(self.action))):.6g}, beyond [-1, 1]")
        if not math.isfinite(self.policy_age_s) or self.policy_age_s < 0:
            raise WireError(f"episode policy age {self.policy_age_s} must be finite and >= 0")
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
    def from_envelope(cls, env: dict[str, Any], limits: EpisodeLimits | None = None) -> Episode:
        """The episode an envelope holds, checked completely (:meth:`validate`); raises :class:`WireError`
        for anything else, never another error, whatever the envelope holds."""
        if not isinstance(env, dict):
            raise WireError(f"an episode envelope is a map, got {type(env).__name__}")
        if require(env, "kind", str) != "episode":
            raise WireError(f"expected an episode envelope, got kind {_shown(env.get('kind'))}")
        try:
            collector_id = check_collector_id(env.get("collector_id"))
        except CollectorIdError as exc:
            raise WireError(str(exc)) from exc
        ep = cls(
            collector_id=collector_id,
            seq=_int(env, "seq"),
            index=_int(env, "index"),
            policy_version=_int(env, "policy_version"),
            policy_age_s=_number(env, "policy_age_s"),
            t=require(env, "t", np.ndarray).astype(np.float64),
            policy_input=require(env, "policy_input", np.ndarray).astype(np.float32),
            observation=require(env, "observation", np.ndarray).astype(np.float32),
            action=require(env, "action", np.ndarray).astype(np.float32),
            terminated=require(env, "terminated", bool),
            truncated=require(env, "truncated", bool),
            end_reason=_text(env, "end_reason"),
            mocap=MocapTrack(
                t=require(env, "mocap_t", np.ndarray).astype(np.float64),
                pos=require(env, "mocap_pos", np.ndarray).astype(np.float64),
                tracked=require(env, "mocap_tracked", np.ndarray).astype(bool),
            ),
            mocap_body=_text(env, "mocap_body", ""),
            safety_events=_safety_events(env),
            stats=_stats(env),
        )
        ep.validate(limits)
        return ep
