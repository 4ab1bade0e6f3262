r"""The safety supervisor: every watchdog of docs/DESIGN.md §7, each with a threshold in config, a reason code and a log entry.

The control loop builds one :class:`SafetySnapshot` per bus cycle from the drivers' replies, the IMU, the mocap
pose and its own timing, and calls :meth:`Supervisor.check`; before sending new set-points it calls
:meth:`Supervisor.check_commands`. Either returns the first :class:`SafetyEvent` that tripped (or None); the loop
then ends the episode through SafeStop. Every trip is appended to :attr:`Supervisor.events` and logged on the
``minitaur_hil.safety`` logger; :meth:`SafetyEvent.to_message` is the /safety log record.

Watchdogs and their config (``SafetyConfig`` unless noted):

========================  ======================================================  ==========================
reason                    trips when                                              threshold
========================  ======================================================  ==========================
fall_tilt                 \|roll\| > fall_roll_rad or \|pitch\| > fall_pitch_rad  fall_roll_rad, fall_pitch_rad
fall_height               mocap base z < min_base_height_m                        min_base_height_m
roll_limit                \|roll\| > roll_limit_rad (hard limit)                  roll_limit_rad
joint_limit               a measured angle outside legs.joint_* ± margin          joint_margin_rad
command_limit             a command outside legs.joint_min/max_rad                LegConfig joint limits
command_rate              \|Δq_cmd\| / Δt > max_command_rate_rad_s                max_command_rate_rad_s
motor_fault               a reply carries a non-zero error code                   (any code)
motor_temperature         temperature > the limit, or unusable (None = off)       motor_temperature_max_c
can_timeout               one motor misses can_timeout_cycles replies in a row    can_timeout_cycles
imu_timeout               IMU sample older than imu_timeout_s, or none            imu_timeout_s
mocap_stale               no pose, or one older than mocap_max_age_s              mocap_max_age_s
mocap_untracked           mocap_untracked_steps untracked poses in a row          mocap_untracked_steps
workspace                 mocap x/y outside workspace_x_m / workspace_y_m         workspace_x_m, workspace_y_m
overrun_streak            overrun_streak overruns in a row                        overrun_streak
link_loss                 a link silent for longer than link_loss_s               link_loss_s
operator_stop             the operator asked (Ctrl-C, SIGTERM, key)               —
non_finite                NaN/inf in an IMU or motor reading                      —
========================  ======================================================  ==========================

Mocap watchdogs run only when ``mocap_required``; any reason can be switched off with ``disabled``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from minitaur_hil.config import LegConfig, SafetyConfig
from minitaur_hil.safety.reasons import ReasonCode

__all__ = ["SafetyEvent", "SafetySnapshot", "Supervisor"]

LOG = logging.getLogger("minitaur_hil.safety")

FloatArray = NDArray[np.float64]
_MOCAP_REASONS = frozenset(
    {ReasonCode.FALL_HEIGHT, ReasonCode.MOCAP_STALE, ReasonCode.MOCAP_UNTRACKED, ReasonCode.WORKSPACE}
)


@dataclass(frozen=True, slots=True)
class SafetySnapshot:
    """What the supervisor sees of one bus cycle. Ages are in seconds on the loop's clock; None = never seen."""

    t: float
    motor_q: FloatArray
    motor_fresh: tuple[bool, ...]
    motor_fault: tuple[int, ...]
    motor_temperature: FloatArray
    roll: float
    pitch: float
    roll_rate: float = 0.0
    pitch_rate: float = 0.0
    imu_age_s: float | None = 0.0
    mocap_pos: tuple[float, float, float] | None = None
    mocap_tracked: bool = False
    mocap_age_s: float | None = None
    overrun: bool = False
    link_silent_s: float | None = None
    operator_stop: str | None = None


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """One trip: what, when, the value that tripped and the threshold it crossed."""

    reason: ReasonCode
    message: str
    t: float
    value: float | None = None
    threshold: float | None = None
    motor: int | None = None

    def to_message(self) -> dict[str, Any]:
        """The /safety log record (JSON-ready)."""
        return {
            "reason": self.reason.value,
            "message": self.message,
            "t": self.t,
            "value": self.value,
            "threshold": self.threshold,
            "motor": self.motor,
            "terminal": self.reason.terminal,
        }


@dataclass
class _Streaks:
    can_misses: list[int] = field(default_factory=lambda: [0] * 8)
    untracked: int = 0
    overruns: int = 0


class Supervisor:
    """Runs every watchdog on each snapshot. Stateful (streak counters): call :meth:`reset` per episode."""

    def __init__(
        self,
        safety: SafetyConfig,
        legs: LegConfig,
        *,
        mocap_required: bool = True,
        disabled: frozenset[ReasonCode] = frozenset(),
    ) -> None:
        self.safety = safety
        self.legs = legs
        self.disabled = set(disabled) | (set() if mocap_required else set(_MOCAP_REASONS))
        self.events: list[SafetyEvent] = []
        self._streaks = _Streaks()
        self._last_command: FloatArray | None = None
        self._last_command_t = 0.0

    def reset(self) -> None:
        """Clear the streak counters and the command history (events are kept for the run's log)."""
        self._streaks = _Streaks()
        self._last_command = None

    def check(self, snap: SafetySnapshot) -> SafetyEvent | None:
        """Run the state watchdogs on one cycle; the first trip is logged, kept and returned."""
        self._update_streaks(snap)
        for watchdog in (
            self._operator,
            self._non_finite,
            self._roll_limit,
            self._fall_tilt,
            self._motor_fault,
            self._can_timeout,
            self._joint_limit,
            self._motor_temperature,
            self._imu_timeout,
            self._mocap_stale,
            self._mocap_untracked,
            self._fall_height,
            self._workspace,
            self._overrun,
            self._link,
        ):
            event = watchdog(snap)
            if event is not None and event.reason not in self.disabled:
                return self._trip(event)
        return None

    def check_commands(self, q_cmd: FloatArray, t: float) -> SafetyEvent | None:
        """Check the set-points about to be sent: inside the joint limits and below the rate limit.

        ``t`` is the loop time of the command; the rate is measured against the previous accepted command.
        """
        q = np.asarray(q_cmd, dtype=np.float64)
        low, high = self.legs.joint_min_rad, self.legs.joint_max_rad
        outside = np.flatnonzero(~np.isfinite(q) | (q < low - 1e-9) | (q > high + 1e-9))
        if outside.size and ReasonCode.COMMAND_LIMIT not in self.disabled:
            i = int(outside[0])
            return self._trip(
                SafetyEvent(
                    ReasonCode.COMMAND_LIMIT,
                    f"motor {i} command {q[i]:.3f} rad outside [{low}, {high}] rad",
                    t,
                    float(q[i]),
                    high if q[i] > high else low,
                    i,
                )
            )
        previous, self._last_command = self._last_command, q.copy()
        dt, self._last_command_t = t - self._last_command_t, t
        if previous is None or dt <= 0 or ReasonCode.COMMAND_RATE in self.disabled:
            return None
        rates = np.abs(q - previous) / dt
        i = int(np.argmax(rates))
        if rates[i] > self.safety.max_command_rate_rad_s:
            return self._trip(
                SafetyEvent(
                    ReasonCode.COMMAND_RATE,
                    f"motor {i} command rate {rates[i]:.1f} rad/s above {self.safety.max_command_rate_rad_s}",
                    t,
                    float(rates[i]),
                    self.safety.max_command_rate_rad_s,
                    i,
                )
            )
        return None

    def note_command(self, q_cmd: FloatArray, t: float) -> None:
        """Record a command sent outside :meth:`check_commands` (hold cycles, stand ramps) for the rate check."""
        self._last_command = np.asarray(q_cmd, dtype=np.float64).copy()
        self._last_command_t = t

    def _trip(self, event: SafetyEvent) -> SafetyEvent:
        self.events.append(event)
        LOG.warning("safety trip %s: %s", event.reason.value, event.message)
        return event

    def _update_streaks(self, snap: SafetySnapshot) -> None:
        s = self._streaks
        for i, fresh in enumerate(snap.motor_fresh):
            s.can_misses[i] = 0 if fresh else s.can_misses[i] + 1
        s.untracked = s.untracked + 1 if (snap.mocap_pos is not None and not snap.mocap_tracked) else 0
        s.overruns = s.overruns + 1 if snap.overrun else 0

    # Each watchdog returns an event or None; thresholds come from config only.

    def _operator(self, snap: SafetySnapshot) -> SafetyEvent | None:
        if snap.operator_stop is None:
            return None
        return SafetyEvent(ReasonCode.OPERATOR_STOP, f"operator stop ({snap.operator_stop})", snap.t)

    def _non_finite(self, snap: SafetySnapshot) -> SafetyEvent | None:
        imu = (snap.roll, snap.pitch, snap.roll_rate, snap.pitch_rate)
        if not all(math.isfinite(v) for v in imu):
            return SafetyEvent(ReasonCode.NON_FINITE, f"IMU reading not finite: {imu}", snap.t)
        bad = np.flatnonzero(~np.isfinite(snap.motor_q) & np.asarray(snap.motor_fresh, dtype=bool))
        if bad.size:
            i = int(bad[0])
            return SafetyEvent(ReasonCode.NON_FINITE, f"motor {i} angle not finite", snap.t, motor=i)
        return None

    def _roll_limit(self, snap: SafetySnapshot) -> SafetyEvent | None:
        limit = self.safety.roll_limit_rad
        if abs(snap.roll) <= limit:
            return None
        return SafetyEvent(
            ReasonCode.ROLL_LIMIT, f"roll {snap.roll:.3f} rad beyond ±{limit}", snap.t, snap.roll, limit
        )

    def _fall_tilt(self, snap: SafetySnapshot) -> SafetyEvent | None:
        cfg = self.safety
        if abs(snap.roll) > cfg.fall_roll_rad:
            return SafetyEvent(
                ReasonCode.FALL_TILT, f"fall: roll {snap.roll:.3f} rad", snap.t, snap.roll, cfg.fall_roll_rad
            )
        if abs(snap.pitch) > cfg.fall_pitch_rad:
            return SafetyEvent(
                ReasonCode.FALL_TILT,
                f"fall: pitch {snap.pitch:.3f} rad",
                snap.t,
                snap.pitch,
                cfg.fall_pitch_rad,
            )
        return None

    def _fall_height(self, snap: SafetySnapshot) -> SafetyEvent | None:
        if snap.mocap_pos is None or not snap.mocap_tracked:
            return None
        z, limit = snap.mocap_pos[2], self.safety.min_base_height_m
        if z >= limit:
            return None
        return SafetyEvent(
            ReasonCode.FALL_HEIGHT, f"fall: base height {z:.3f} m below {limit} m", snap.t, z, limit
        )

    def _joint_limit(self, snap: SafetySnapshot) -> SafetyEvent | None:
        margin = self.safety.joint_margin_rad
        low, high = self.legs.joint_min_rad - margin, self.legs.joint_max_rad + margin
        q = snap.motor_q
        fresh = np.asarray(snap.motor_fresh, dtype=bool)
        outside = np.flatnonzero(fresh & np.isfinite(q) & ((q < low) | (q > high)))
        if not outside.size:
            return None
        i = int(outside[0])
        return SafetyEvent(
            ReasonCode.JOINT_LIMIT,
            f"motor {i} at {q[i]:.3f} rad outside [{low:.2f}, {high:.2f}] rad",
            snap.t,
            float(q[i]),
            high if q[i] > high else low,
            i,
        )

    def _motor_fault(self, snap: SafetySnapshot) -> SafetyEvent | None:
        for i, code in enumerate(snap.motor_fault):
            if code:
                return SafetyEvent(
                    ReasonCode.MOTOR_FAULT, f"motor {i} fault code {code}", snap.t, float(code), 0.0, i
                )
        return None

    def _motor_temperature(self, snap: SafetySnapshot) -> SafetyEvent | None:
        limit = self.safety.motor_temperature_max_c
        if limit is None:
            return None
        temps = np.asarray(snap.motor_temperature, dtype=np.float64)
        # A motor that replied without a usable temperature (NaN, inf) cannot be watched: that is a trip, never
        # a pass (a motor that did not reply at all is the CAN-timeout watchdog's).
        fresh = np.asarray(snap.motor_fresh, dtype=bool)
        blind = np.flatnonzero(fresh & ~np.isfinite(temps))
        if blind.size:
            i = int(blind[0])
            return SafetyEvent(
                ReasonCode.MOTOR_TEMPERATURE,
                f"motor {i} reports no usable temperature ({temps[i]}): check its reply_len, "
                f"temperature_scale and temperature_offset",
                snap.t,
                float(temps[i]),
                limit,
                i,
            )
        hot = np.flatnonzero(temps > limit)
        if not hot.size:
            return None
        i = int(hot[0])
        return SafetyEvent(
            ReasonCode.MOTOR_TEMPERATURE,
            f"motor {i} at {temps[i]:.1f} °C above {limit} °C",
            snap.t,
            temps[i],
            limit,
            i,
        )

    def _can_timeout(self, snap: SafetySnapshot) -> SafetyEvent | None:
        limit = self.safety.can_timeout_cycles
        for i, misses in enumerate(self._streaks.can_misses):
            if misses >= limit:
                return SafetyEvent(
                    ReasonCode.CAN_TIMEOUT,
                    f"motor {i} missed {misses} replies in a row",
                    snap.t,
                    misses,
                    limit,
                    i,
                )
        return None

    def _imu_timeout(self, snap: SafetySnapshot) -> SafetyEvent | None:
        limit = self.safety.imu_timeout_s
        if snap.imu_age_s is None:
            return SafetyEvent(ReasonCode.IMU_TIMEOUT, "no IMU sample received", snap.t, None, limit)
        if snap.imu_age_s > limit:
            return SafetyEvent(
                ReasonCode.IMU_TIMEOUT,
                f"IMU sample {snap.imu_age_s * 1e3:.0f} ms old",
                snap.t,
                snap.imu_age_s,
                limit,
            )
        return None

    def _mocap_stale(self, snap: SafetySnapshot) -> SafetyEvent | None:
        limit = self.safety.mocap_max_age_s
        if snap.mocap_pos is None or snap.mocap_age_s is None:
            return SafetyEvent(ReasonCode.MOCAP_STALE, "no mocap pose received", snap.t, None, limit)
        if snap.mocap_age_s > limit:
            return SafetyEvent(
                ReasonCode.MOCAP_STALE,
                f"mocap pose {snap.mocap_age_s * 1e3:.0f} ms old",
                snap.t,
                snap.mocap_age_s,
                limit,
            )
        return None

    def _mocap_untracked(self, snap: SafetySnapshot) -> SafetyEvent | None:
        limit = self.safety.mocap_untracked_steps
        if self._streaks.untracked < limit:
            return None
        count = self._streaks.untracked
        return SafetyEvent(
            ReasonCode.MOCAP_UNTRACKED, f"body untracked for {count} cycles", snap.t, count, limit
        )

    def _workspace(self, snap: SafetySnapshot) -> SafetyEvent | None:
        if snap.mocap_pos is None or not snap.mocap_tracked:
            return None
        x, y, _ = snap.mocap_pos
        (x0, x1), (y0, y1) = self.safety.workspace_x_m, self.safety.workspace_y_m
        if x0 <= x <= x1 and y0 <= y <= y1:
            return None
        return SafetyEvent(
            ReasonCode.WORKSPACE,
            f"base at x={x:.2f}, y={y:.2f} m outside x∈[{x0}, {x1}], y∈[{y0}, {y1}]",
            snap.t,
        )

    def _overrun(self, snap: SafetySnapshot) -> SafetyEvent | None:
        limit = self.safety.overrun_streak
        count = self._streaks.overruns
        if count < limit:
            return None
        return SafetyEvent(ReasonCode.OVERRUN_STREAK, f"{count} loop overruns in a row", snap.t, count, limit)

    def _link(self, snap: SafetySnapshot) -> SafetyEvent | None:
        limit = self.safety.link_loss_s
        if snap.link_silent_s is None or snap.link_silent_s <= limit:
            return None
        return SafetyEvent(
            ReasonCode.LINK_LOSS,
            f"link silent for {snap.link_silent_s:.1f} s",
            snap.t,
            snap.link_silent_s,
            limit,
        )
