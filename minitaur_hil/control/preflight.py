"""Pre-flight check before the first episode (and on the operator's request): a table of checks, all of which
must pass before motors are enabled.

Checks: every motor replies (to limp commands: kp = kd = 0, harmless while disabled), no fault codes, motor
temperatures below the limit, joint angles inside the limits (a folded leg would be pulled hard on enable), the
IMU live and the robot upright, mocap live / tracked / inside the workspace, the calibration loaded, and the
estimated bus load below ``bus.max_load`` (worst-case stuffed frame lengths, docs/reference/can_bus_budget.md §1–2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from minitaur_hil.can.motor_bus import MotorCommand, MotorState
from minitaur_hil.config import BusConfig
from minitaur_hil.control.devices import readings_from_states
from minitaur_hil.control.opened_robot import OpenedRobot
from minitaur_hil.robot.io import MotorReadings

__all__ = ["CheckRow", "PreflightReport", "bus_load", "run_preflight", "worst_case_frame_bits"]

#: The MIT firmware's command watchdog (STM32 default), ms.
MOTOR_WATCHDOG_MS = 25.0
#: IMU frames per sample on the bus (Euler, rate of turn, sample time, status) and their payload bytes.
_IMU_FRAME_BYTES = (6, 6, 4, 4)


@dataclass(frozen=True, slots=True)
class CheckRow:
    name: str
    ok: bool
    detail: str


@dataclass(frozen=True, slots=True)
class PreflightReport:
    rows: tuple[CheckRow, ...]

    @property
    def ok(self) -> bool:
        return all(row.ok for row in self.rows)

    @property
    def failures(self) -> list[CheckRow]:
        return [row for row in self.rows if not row.ok]


def worst_case_frame_bits(data_bytes: int) -> int:
    """Bits of a classic standard-ID frame with worst-case stuffing: 47 + 8n + ⌊(33 + 8n)/4⌋."""
    return 47 + 8 * data_bytes + (33 + 8 * data_bytes) // 4


def bus_load(session: OpenedRobot, imu_rate_hz: float | None = None, bus: BusConfig | None = None) -> float:
    """Fraction of one bus (default: the IMU's) the loop uses: a command and a reply per motor on it per bus
    cycle, plus the IMU's frames when it carries the IMU."""
    cfg = session.config
    bus = bus or cfg.bus
    names = set(cfg.bus_motors(bus))
    motors = [m for m in cfg.motors if m.name in names]
    per_cycle = sum(worst_case_frame_bits(8) + worst_case_frame_bits(m.reply_len) for m in motors)
    if not bus.imu:
        imu_hz = 0.0
    elif imu_rate_hz is not None:
        imu_hz = imu_rate_hz
    elif session.emulator is not None and cfg.emulator.clock == "lockstep":
        imu_hz = cfg.rates.bus_hz  # the lockstep emulator sends one IMU sample per bus cycle
    else:
        imu_hz = bus.imu_rate_hz
    imu_bits = imu_hz * sum(worst_case_frame_bits(n) for n in _IMU_FRAME_BYTES)
    return (per_cycle * cfg.rates.bus_hz + imu_bits) / bus.bitrate


def _poll(session: OpenedRobot, cycles: int) -> tuple[list[str], np.ndarray, MotorReadings]:
    """Limp cycles on every bus; (names, replied ``cycles`` times, last readings), in the buses' order."""
    names: list[str] = []
    replied_parts: list[np.ndarray] = []
    states: list[MotorState] = []
    for bus in session.motor_buses:
        if bus.enabled:
            raise RuntimeError("pre-flight runs with the motors disabled")
        limp = [MotorCommand.limp()] * len(bus.configs)
        # Each motor must answer ``cycles`` times, within a few more cycles than that: one cycle that a loaded
        # computer (or a bus error frame) made late is not a silent motor; a motor that never answers still is.
        need = max(cycles, 1)
        counts = np.zeros(len(bus.configs), dtype=int)
        for _ in range(2 * need + 2):
            last = bus.cycle(limp)
            counts += np.array([s.fresh for s in last], dtype=int)
            if (counts >= need).all():
                break
        replied = counts >= need
        names.extend(bus.names)
        replied_parts.append(replied)
        states.extend(last)
    return names, np.concatenate(replied_parts), readings_from_states(states)


def run_preflight(session: OpenedRobot, cycles: int = 3) -> PreflightReport:
    """Poll the robot with limp commands for ``cycles`` bus cycles and check what came back. Enables nothing.

    (In lockstep emulation each cycle is a physics period of a limp robot, which sinks: keep ``cycles`` small.)"""
    cfg = session.config
    names, replied, readings = _poll(session, cycles)
    rows: list[CheckRow] = []

    missing = [name for name, ok in zip(names, replied, strict=True) if not ok]
    rows.append(
        CheckRow(
            "motors reply",
            not missing,
            f"{int(replied.sum())}/{len(replied)} answered {cycles} limp commands"
            + (f"; silent: {missing}" if missing else ""),
        )
    )
    faults = {names[i]: code for i, code in enumerate(readings.fault) if code}
    rows.append(CheckRow("motor faults", not faults, "none" if not faults else str(faults)))
    rows.append(_temperature_row(names, readings.temperature, cfg.safety.motor_temperature_max_c))
    margin = cfg.safety.joint_margin_rad
    low, high = cfg.legs.joint_min_rad - margin, cfg.legs.joint_max_rad + margin
    q = readings.q
    outside = [names[i] for i in range(len(q)) if not (np.isfinite(q[i]) and low <= q[i] <= high)]
    detail = (
        f"[{np.nanmin(q):.2f}, {np.nanmax(q):.2f}] rad within [{low:.2f}, {high:.2f}]"
        if not outside
        else f"outside [{low:.2f}, {high:.2f}] rad: {outside}"
    )
    if outside and session.is_emulated:
        # A disabled emulated robot sinks while the check polls it; it is reset right before each episode.
        detail += " (emulator: reset to the start pose before each episode)"
    rows.append(CheckRow("joint angles in limits", not outside or session.is_emulated, detail))
    imu = session.io.imu.latest()
    rows.append(
        CheckRow(
            "IMU live",
            imu.fresh and imu.age_s is not None,
            "no sample"
            if imu.age_s is None
            else f"age {imu.age_s * 1e3:.0f} ms, t_sample {imu.t_sample:.3f} s",
        )
    )
    upright = abs(imu.roll) <= cfg.safety.fall_roll_rad and abs(imu.pitch) <= cfg.safety.fall_pitch_rad
    rows.append(CheckRow("robot upright", upright, f"roll {imu.roll:+.3f} rad, pitch {imu.pitch:+.3f} rad"))
    rows.extend(_mocap_rows(session))
    cal = session.calibration
    rows.append(CheckRow("calibration loaded", True, f"{session.calibration_source} (robot {cal.robot!r})"))
    for bus in cfg.buses:
        load = bus_load(session, bus=bus)
        label = "bus load" if len(cfg.buses) == 1 else f"bus load {bus.name}"
        rows.append(
            CheckRow(
                label,
                load <= bus.max_load,
                f"{load * 100:.0f} % of {bus.bitrate / 1e6:g} Mbit/s at {cfg.rates.bus_hz:g} Hz "
                f"(limit {bus.max_load * 100:.0f} %)",
            )
        )
    rows.append(_watchdog_row(session))
    return PreflightReport(tuple(rows))


def _temperature_row(names: list[str], temps: np.ndarray, limit: float | None) -> CheckRow:
    """Every motor below the limit. A motor without a usable temperature fails: the over-temperature watchdog
    cannot watch it (6-byte replies carry no temperature byte; a bad temperature_scale gives NaN)."""
    finite = np.isfinite(temps)
    hottest = f"max {float(np.max(temps[finite])):.0f} °C" if finite.any() else "no temperature"
    if limit is None:
        return CheckRow("motor temperature", True, f"{hottest}; check off (safety.motor_temperature_max_c)")
    blind = [name for name, ok in zip(names, finite, strict=True) if not ok]
    if blind:
        return CheckRow(
            "motor temperature",
            False,
            f"no usable temperature from {blind}: use 8-byte replies (reply_len = 8) and check "
            "temperature_scale/temperature_offset, or, for motors without a temperature sensor, set "
            'safety.motor_temperature_max_c = "off"',
        )
    hot = [name for name, t in zip(names, temps, strict=True) if t > limit]
    detail = f"{hottest} (limit {limit} °C)" + (f"; too hot: {hot}" if hot else "")
    return CheckRow("motor temperature", not hot, detail)


def _watchdog_row(session: OpenedRobot) -> CheckRow:
    """The STM32 firmware goes limp after 25 ms without a command (docs/reference/mit_motor_can.md §9): on hardware the bus must
    repeat set-points at least twice per watchdog period, so one late cycle does not drop the robot."""
    cfg = session.config
    period_ms = 1e3 / cfg.rates.bus_hz
    margin_ok = period_ms <= MOTOR_WATCHDOG_MS / 2
    lockstep = session.is_emulated and cfg.emulator.clock == "lockstep"
    detail = f"a command every {period_ms:.1f} ms; motor watchdog {MOTOR_WATCHDOG_MS:.0f} ms"
    if lockstep:
        return CheckRow("command rate vs motor watchdog", True, detail + " (lockstep: sim time, no deadline)")
    if not margin_ok:
        needed = math.ceil(2e3 / MOTOR_WATCHDOG_MS / cfg.rates.policy_hz - 1e-9)
        detail += f": set rates.bus_multiple >= {needed}"
    return CheckRow("command rate vs motor watchdog", margin_ok or session.is_emulated, detail)


def _mocap_rows(session: OpenedRobot) -> list[CheckRow]:
    cfg = session.config
    if session.io.mocap is None:
        if cfg.mocap.required:
            return [CheckRow("mocap live", False, "no mocap source configured (mocap.url)")]
        return [CheckRow("mocap live", True, "not required (mocap.required = false)")]
    pose = session.io.mocap.latest()
    if pose is None:
        return [
            CheckRow("mocap live", not cfg.mocap.required, f"no pose of body {cfg.mocap.body!r} received")
        ]
    x, y, z = pose.pos
    (x0, x1), (y0, y1) = cfg.safety.workspace_x_m, cfg.safety.workspace_y_m
    inside = x0 <= x <= x1 and y0 <= y <= y1
    return [
        CheckRow(
            "mocap live", pose.tracked, f"frame {pose.frame}, {'tracked' if pose.tracked else 'UNTRACKED'}"
        ),
        CheckRow("inside workspace", inside, f"x {x:+.2f} m, y {y:+.2f} m, z {z:.3f} m"),
    ]
