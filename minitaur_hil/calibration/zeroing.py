"""The firmware zero (``FF..FE``), done safely: preconditions, the reference's warnings, verification.

``MotorBus.zero`` (drivers) sends the frame, waits out the motor's silence and checks ``|position|``. Around it
this module adds what an operator-facing command needs (``docs/reference/mit_motor_can.md`` §9, "Zero"):

- refuse unless the motors are disabled, every motor to be zeroed answers a zero-gain poll, reports no fault
  and is still (the zero is taken wherever the joint is at that instant);
- the warnings to show and confirm (flash write, ~1-1.5 s of silence, forgotten at power-off on some
  motors, calibration offsets made stale);
- a second verification after the silence, by absolute value (the dfki signed-test bug), and a report of
  how far each motor's frame moved, so host-side offsets can be shifted (``shift_offsets_after_zero``).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from minitaur_hil.calibration.model import Calibration, provenance_now, with_motors
from minitaur_hil.calibration.refusal import CalibrationRefusedError, Problem
from minitaur_hil.can.motor_bus import FAULT_NAMES, MotorBus, MotorBusError, MotorCommand

ZERO_WARNINGS: tuple[str, ...] = (
    (
        "The firmware zero makes each motor's CURRENT position read 0: put the joints where you want their "
        "zero (normally the reference pose of calibration/FORMAT.md) and keep them still."
    ),
    "Only while disabled: on mbed firmware a zero in motor mode makes a running PD jump to the new frame.",
    "STM32 firmware WRITES FLASH on every zero (limited write cycles): never script it in a loop.",
    "Each motor is SILENT for about 1-1.5 s afterwards while it writes flash; that is expected, not a fault.",
    "Some motors (AK80-64) forget the zero at power-off; the calibration file's offsets stay the reference.",
    (
        "Calibration offsets of these motors are stale afterwards: shift them (the report gives the amount) "
        "or run `minitaur-hil calibrate motors` again."
    ),
)


@dataclass(frozen=True)
class ZeroSettings:
    #: |position| after zeroing must be at most this (rad).
    tolerance_rad: float = 0.02
    #: How long to wait for the motors to answer and verify after the zero frame (s).
    timeout_s: float = 3.0
    #: Zero-gain polls before (stillness) and after (verification).
    polls: int = 10
    poll_rate_hz: float = 50.0
    #: Peak-to-peak (rad) over the polls before the zero above which a joint is moving.
    max_motion_rad: float = 0.005


@dataclass(frozen=True)
class ZeroReport:
    """One motor: raw position before the zero, after it, and the verification."""

    name: str
    before: float
    after: float
    verified: bool


def _poll(
    bus: MotorBus, names: Sequence[str], settings: ZeroSettings, sleep: Callable[[float], None]
) -> tuple[dict[str, list[float]], dict[str, set[int]]]:
    positions: dict[str, list[float]] = {n: [] for n in names}
    faults: dict[str, set[int]] = {n: set() for n in names}
    for _ in range(settings.polls):
        for state in bus.cycle([MotorCommand.limp()] * len(bus.names)):
            if state.name in positions and state.fresh:
                positions[state.name].append(state.q_motor)
                if state.fault:
                    faults[state.name].add(state.fault)
        sleep(1.0 / settings.poll_rate_hz)
    return positions, faults


def check_before_zero(
    bus: MotorBus,
    names: Sequence[str],
    settings: ZeroSettings | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> tuple[dict[str, float], list[Problem]]:
    """Raw positions of ``names`` now, and every reason not to zero them."""
    settings = settings or ZeroSettings()
    if bus.enabled:
        return {}, [Problem("bus", "aborted", "motors are enabled: disable them before a firmware zero")]
    positions, faults = _poll(bus, names, settings, sleep)
    problems: list[Problem] = []
    before: dict[str, float] = {}
    for name in names:
        values = positions[name]
        if len(values) < settings.polls // 2 + 1:
            problems.append(Problem(name, "no-reply", f"answered {len(values)} of {settings.polls} polls"))
            continue
        if faults[name]:
            codes = ", ".join(f"{c} ({FAULT_NAMES.get(c, 'unknown')})" for c in sorted(faults[name]))
            problems.append(Problem(name, "fault", f"motor reports error code {codes}"))
        if max(values) - min(values) > settings.max_motion_rad:
            problems.append(
                Problem(
                    name, "moving", f"moved {max(values) - min(values):.4f} rad while polled: hold it still"
                )
            )
        before[name] = statistics.fmean(values)
    return before, problems


def safe_zero(
    bus: MotorBus,
    names: Sequence[str] | None = None,
    *,
    confirm: Callable[[str], bool],
    settings: ZeroSettings | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> list[ZeroReport]:
    """Firmware-zero ``names`` (default all) after the checks and the operator's confirmation.

    :param confirm: shown the warnings and the motors' current positions; False aborts, nothing is sent.
    :raises CalibrationRefusedError: a precondition failed, the operator declined, or verification failed.
    """
    settings = settings or ZeroSettings()
    targets = list(names) if names is not None else list(bus.names)
    unknown = [n for n in targets if n not in bus.names]
    if unknown:
        raise CalibrationRefusedError(
            "firmware zero", [Problem(n, "aborted", "no such motor on this bus") for n in unknown]
        )
    before, problems = check_before_zero(bus, targets, settings, sleep)
    if problems:
        raise CalibrationRefusedError("firmware zero", problems)
    positions = ", ".join(f"{n} {before[n]:+.4f} rad" for n in targets)
    message = "\n".join([*ZERO_WARNINGS, f"Current raw positions: {positions}.", "Zero these motors now?"])
    if not confirm(message):
        raise CalibrationRefusedError(
            "firmware zero", [Problem("operator", "aborted", "declined; nothing was sent")]
        )
    try:
        bus.zero(targets, timeout_s=settings.timeout_s, tolerance_rad=settings.tolerance_rad)
    except MotorBusError as exc:
        raise CalibrationRefusedError("firmware zero", [Problem("bus", "aborted", str(exc))]) from None
    # Verify again once the silence is over: every motor answers and reads |q| within the tolerance.
    after, faults = _poll(bus, targets, settings, sleep)
    reports, problems = [], []
    for name in targets:
        values = after[name]
        if not values:
            problems.append(
                Problem(name, "no-reply", "silent after the zero beyond the expected flash write")
            )
            continue
        value = statistics.fmean(values)
        verified = all(abs(v) <= settings.tolerance_rad for v in values) and not faults[name]
        if not verified:
            problems.append(
                Problem(
                    name,
                    "out-of-range",
                    f"reads {value:+.4f} rad after zeroing (|q| must be <= {settings.tolerance_rad} rad)",
                )
            )
        reports.append(ZeroReport(name, before[name], value, verified))
    if problems:
        raise CalibrationRefusedError("firmware zero verification", problems)
    return reports


def shift_offsets_after_zero(cal: Calibration, reports: Sequence[ZeroReport]) -> Calibration:
    """The calibration with offsets moved into each zeroed motor's new frame (``offset - before``).

    The raw frame moved by ``before - after`` at the zero; with ``q_joint = d (raw - offset)`` unchanged for the
    same joint angle, the new offset is ``offset - (before - after)``.
    """
    shifts = {r.name: r.before - r.after for r in reports}
    motors = [
        m.model_copy(update={"offset": m.offset - shifts[m.name]}) if m.name in shifts else m
        for m in cal.motors
    ]
    text = ", ".join(f"{n} {s:+.4f}" for n, s in shifts.items())
    return with_motors(cal, motors, provenance_now("firmware-zero-shift", f"frames shifted by (rad): {text}"))
