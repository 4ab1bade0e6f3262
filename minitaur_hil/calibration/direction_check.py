"""The direction check: a small, slow, low-gain commanded motion of one motor at a time, and an observer.

The direction in a calibration decides which way a motor turns for a positive joint step; only someone (or
something) watching the joint can tell whether that is right. ``check_directions`` enables the motors, holds
them at low gain, moves each by a small step and back, and asks the ``MotionObserver`` what it saw. A leg
that cannot move one way (toes on the ground) is tried the other way. Motors are disabled on every exit.

From the enable to the disable one background thread cycles the bus at the check's fixed rate
(:class:`BusHold`), holding the last set-points, and the motions are handed to it; the observer is asked in
the caller's thread while the hold goes on. An operator takes seconds to answer, and the firmware's command
watchdog (25 ms on the STM32 firmware) would otherwise drop every enabled motor to zero gain at each
question: the held leg would sag, and the return ramp would then yank it from its set-point.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol, Self

from minitaur_hil.calibration.refusal import CalibrationRefusedError, Problem
from minitaur_hil.can.motor_bus import MotorBus, MotorBusError, MotorCommand, MotorState


class MotionObserver(Protocol):
    """Whoever watches the joint during the direction check: the operator, or an emulator's ground truth."""

    def before(self, motor: str, expectation: str, step_rad: float) -> None:
        """Called with the motion about to happen: described for a person, and as a joint-angle step."""

    def after(self, motor: str) -> int:
        """+1: the joint moved as described (by about ``step_rad``); -1: the opposite way; 0: no motion seen."""
        ...


class _SeesJoints(Protocol):
    def joint_angle(self, name: str) -> float: ...


class RigObserver:
    """An observer that reads the true joint angles of a rig (``can.stand_rig.StandRig``): no operator needed."""

    def __init__(self, rig: _SeesJoints, min_fraction: float = 0.3) -> None:
        self.rig = rig
        self.min_fraction = min_fraction
        self._before: dict[str, tuple[float, float]] = {}
        self.log: list[str] = []

    def before(self, motor: str, expectation: str, step_rad: float) -> None:
        self._before[motor] = (self.rig.joint_angle(motor), step_rad)
        self.log.append(expectation)

    def after(self, motor: str) -> int:
        start, step = self._before.pop(motor)
        return observed_sign(self.rig.joint_angle(motor) - start, step, self.min_fraction)


def observed_sign(moved: float, step_rad: float, min_fraction: float = 0.3) -> int:
    """+1 when a joint moved with the step, -1 against it, 0 when it moved less than ``min_fraction`` of it."""
    if abs(moved) < min_fraction * abs(step_rad):
        return 0
    return 1 if moved * step_rad > 0 else -1


@dataclass(frozen=True)
class DirectionCheckSettings:
    """The small, slow, low-gain motion of the direction check."""

    step_rad: float = 0.1
    duration_s: float = 1.0
    settle_s: float = 0.3
    kp: float = 2.0  # N·m/rad: 0.2 N·m at the full step, less than a finger's push
    kd: float = 0.05  # N·m·s/rad
    rate_hz: float = 100.0
    #: The motor must reach this fraction of the commanded step in its own frame.
    min_follow: float = 0.5
    #: Consecutive cycles without a reply from one motor that stop the motion.
    max_missed_cycles: int = 3

    def __post_init__(self) -> None:
        # Negative steps close the leg (toe up): the choice when the toes rest on the ground.
        if not 0.01 <= abs(self.step_rad) <= 0.3:
            raise ValueError(f"|step_rad| must be in [0.01, 0.3] rad (got {self.step_rad})")
        if not 0.0 < self.kp <= 10.0:
            raise ValueError(f"kp must be in (0, 10] N·m/rad for a direction check (got {self.kp})")
        if self.duration_s < 0.2:
            raise ValueError(f"duration_s must be at least 0.2 s for a slow motion (got {self.duration_s})")


@dataclass(frozen=True)
class DirectionResult:
    name: str
    assumed: int
    direction: int
    commanded_raw: float
    followed_raw: float
    observed: int


def describe_motion(name: str, step_rad: float) -> str:
    """What the operator should see when joint ``name`` moves by ``step_rad`` (FORMAT.md angle sense)."""
    way = "DOWN" if step_rad > 0 else "UP"
    toward = "toward the toe" if step_rad > 0 else "away from the toe"
    return (
        f"{name}: its upper link should tip {way} by about {math.degrees(abs(step_rad)):.0f}° "
        f"(from horizontal {toward}), then come back"
    )


class _Ticks:
    """Fixed-rate ticks on the monotonic clock: a cycle that ran long shortens the next wait instead of adding
    to it (one cycle plus a full period can outlast the motors' watchdog on a busy machine)."""

    def __init__(self, rate_hz: float) -> None:
        self.period = 1.0 / rate_hz
        self._next = time.monotonic()

    def delay(self) -> float:
        """Seconds to wait until the next tick (0 when already late)."""
        self._next += self.period
        now = time.monotonic()
        # Late: the next period starts now rather than a burst of cycles catching up.
        self._next = max(self._next, now)
        return self._next - now


@dataclass
class _Ramp:
    """One motion handed to the hold thread: motor ``index`` from ``start`` to ``end`` (raw) in ``steps``."""

    index: int
    start: float
    end: float
    steps: int
    done: threading.Event = field(default_factory=threading.Event)
    #: The states of its last cycle; None when the hold stopped before it was done.
    states: list[MotorState] | None = None
    k: int = 0


class BusHold:
    """The bus's one user while the direction check has the motors enabled: a background thread cycling it at
    ``settings.rate_hz`` with every motor held at its set-point (raw) at the check's low gain.

    ``move`` hands it a ramp of one motor and waits for it; between moves, while the caller asks the observer,
    the thread goes on holding the last set-points. The caller must not touch the bus while the hold runs
    (``MotorBus`` is single-threaded). A fault or a motor that stays silent stops the hold and disables the
    motors at once, from the hold thread (an operator's answer cannot be interrupted); ``problems`` then says
    why and the next ``move`` raises. Leaving the block stops the thread and waits for it, also when the
    observer raised (Ctrl-C at a prompt).
    """

    #: How long leaving the block waits for the thread: one cycle, or a disable, is well within this.
    JOIN_TIMEOUT_S = 5.0
    #: How often a waiting ``move`` checks that the thread is still alive.
    _POLL_S = 0.1

    def __init__(self, bus: MotorBus, targets: Sequence[float], settings: DirectionCheckSettings) -> None:
        self.bus = bus
        self.settings = settings
        self.targets = list(targets)
        #: Why the hold stopped early (empty: it held until the block was left).
        self.problems: list[Problem] = []
        self._lock = threading.Lock()
        self._ramp: _Ramp | None = None
        #: The motor the last motion moved: the one a stop is reported for, as the operator watches it.
        self._moving: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="calibration-hold", daemon=True)

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=self.JOIN_TIMEOUT_S)
        if self._thread.is_alive():
            self.problems.append(Problem("bus", "aborted", "the hold loop did not stop: cut power"))

    def move(self, index: int, start: float, end: float, duration_s: float) -> list[MotorState]:
        """Ramp motor ``index`` from ``start`` to ``end`` (raw) on a cosine profile over ``duration_s`` while the
        others hold; the motor then stays held at ``end``. Returns the states of the ramp's last cycle.

        :raises CalibrationRefusedError: the hold stopped (a fault, a silent motor); the motors are disabled.
        """
        ramp = _Ramp(index, start, end, max(1, round(duration_s * self.settings.rate_hz)))
        with self._lock:
            self._moving = self.bus.names[index]
            if not self.problems:
                self._ramp = ramp
        while not ramp.done.wait(self._POLL_S) and self._thread.is_alive():
            pass
        if ramp.states is None:
            raise CalibrationRefusedError(
                "direction check", self.problems or [Problem("bus", "aborted", "the hold loop stopped")]
            )
        return ramp.states

    def _commands(self) -> list[MotorCommand]:
        with self._lock:
            ramp = self._ramp
            if ramp is not None:
                ramp.k += 1
                blend = 0.5 - 0.5 * math.cos(math.pi * min(1.0, ramp.k / ramp.steps))
                self.targets[ramp.index] = ramp.start + (ramp.end - ramp.start) * blend
            return [MotorCommand.hold(q, self.settings.kp, self.settings.kd) for q in self.targets]

    def _run(self) -> None:
        settings = self.settings
        ticks = _Ticks(settings.rate_hz)
        missed = dict.fromkeys(self.bus.names, 0)
        try:
            while not self._stop.is_set():
                states = self.bus.cycle(self._commands())
                for s in states:
                    missed[s.name] = 0 if s.fresh else missed[s.name] + 1
                # One late reply is bus jitter; a fault or a motor that stays silent stops the motion.
                bad = [s for s in states if s.fault or missed[s.name] >= settings.max_missed_cycles]
                if bad:
                    reasons = ", ".join(f"{s.name} ({s.fault_name if s.fault else 'no reply'})" for s in bad)
                    self._disable(f"stopped the motion: {reasons}", bad[0].name)
                    return
                with self._lock:
                    ramp = self._ramp
                    if ramp is not None and ramp.k >= ramp.steps:
                        ramp.states, self._ramp = states, None
                        ramp.done.set()
                self._stop.wait(ticks.delay())
        except Exception as exc:  # noqa: BLE001 -- whatever went wrong, the motors must not stay enabled unheld
            self._disable(f"the hold loop failed: {exc!r}", "bus")
        finally:
            with self._lock:
                if self._ramp is not None:
                    self._ramp.done.set()  # not done: its states stay None and the waiting move raises

    def _disable(self, why: str, motor: str) -> None:
        with self._lock:
            self.problems.append(Problem(self._moving or motor, "aborted", why))
        unconfirmed = self.bus.disable(kd=self.settings.kd, damp_s=0.1)
        if unconfirmed:
            with self._lock:
                self.problems.append(
                    Problem(", ".join(unconfirmed), "aborted", "did not confirm the disable: cut power")
                )


def _step_and_back(
    holding: BusHold,
    index: int,
    commanded: float,
    step: float,
    observer: MotionObserver,
    settings: DirectionCheckSettings,
) -> tuple[float, float, bool, int]:
    """Move motor ``index`` by ``commanded`` (raw), ask the observer, move back; the hold goes on meanwhile.

    :returns: (commanded, followed, whether it followed, what the observer saw).
    """
    name = holding.bus.names[index]
    observer.before(name, describe_motion(name, step), step)
    start = holding.targets[index]
    holding.move(index, start, start + commanded, settings.duration_s)
    states = holding.move(index, start + commanded, start + commanded, settings.settle_s)
    followed = states[index].q_motor - start
    observed = observer.after(name)
    holding.move(index, start + commanded, start, settings.duration_s)
    holding.move(index, start, start, settings.settle_s)
    ok = followed * commanded > 0 and abs(followed) >= settings.min_follow * abs(commanded)
    return commanded, followed, ok, observed


def check_directions(
    bus: MotorBus,
    assumed: Mapping[str, int],
    observer: MotionObserver,
    settings: DirectionCheckSettings,
) -> dict[str, DirectionResult]:
    """Move each motor by ``settings.step_rad`` (joint side) and back (then the other way if it could not
    move); return the directions found.

    :raises CalibrationRefusedError: when a motor does not follow, a joint's motion is not observed, or a motor
        faults or stops answering (the motors are disabled before it propagates).
    """
    results: dict[str, DirectionResult] = {}
    problems: list[Problem] = []
    try:
        bus.enable()
        with BusHold(bus, [s.q_motor for s in bus.states()], settings) as holding:
            for index, name in enumerate(bus.names):
                # A leg resting on something (toes on the ground) moves only one way: try the other way too.
                attempts = []
                for step in (settings.step_rad, -settings.step_rad):
                    attempt = _step_and_back(holding, index, assumed[name] * step, step, observer, settings)
                    attempts.append(attempt)
                    if attempt[2]:
                        break
                commanded, followed, ok, observed = attempts[-1]
                if not ok:
                    moves = "; ".join(
                        f"commanded {c:+.3f} rad, moved {f:+.3f} rad" for c, f, _, _ in attempts
                    )
                    problems.append(
                        Problem(
                            name,
                            "did-not-follow",
                            f"{moves} in its own frame at kp {settings.kp} N·m/rad: leg blocked, or wrong "
                            "range set",
                        )
                    )
                    continue
                if observed == 0:
                    problems.append(
                        Problem(name, "direction-not-observed", "no motion of the joint was seen")
                    )
                    continue
                results[name] = DirectionResult(
                    name, assumed[name], assumed[name] * observed, commanded, followed, observed
                )
        problems.extend(holding.problems)  # a stop after the last motion, or a hold that did not stop
    except MotorBusError as exc:
        problems.append(Problem("bus", "aborted", str(exc)))
    except CalibrationRefusedError as exc:
        problems.extend(exc.problems)
    finally:
        # Also after the hold disabled them: one more exit costs nothing, a motor left enabled does.
        unconfirmed = bus.disable(kd=settings.kd, damp_s=0.1)
        refused = Problem(", ".join(unconfirmed), "aborted", "did not confirm the disable: cut power")
        if unconfirmed and refused not in problems:
            problems.append(refused)
    if problems:
        raise CalibrationRefusedError("direction check", problems)
    return results
