"""A robot on a stand, built from the drivers' device models, for calibration without hardware.

Eight ``EmulatedMotor`` controllers and an ``EmulatedImu`` are served by a ``DeviceHost`` on an in-process
virtual bus; each motor drives one free joint (inertia and viscous friction, no gravity: the legs hang on a
stand and stay where they are put while the motors are disabled). The rig hides what calibration has to find:

- per motor, the mounting ``direction`` (joint → motor frame) and an ``encoder_offset``: the motor reports
  ``direction * joint + encoder_offset`` (the device model's own ``zero_offset`` does the shift, so a firmware
  zero behaves as on the real motor), plus encoder noise (a hand still on the leg);
- for the IMU, its reading on a level surface (mounting tilt), gyro bias, noise and an optional wobble (the
  robot is being moved).

Physics advances in the host thread after every frame (``on_after_frame``), to the current wall-clock time in
0.5 ms sub-steps, so a commanded motion is followed as fast as the caller cycles the bus. Used by the
calibration tests and by ``minitaur-hil calibrate`` when no robot is configured.
"""

from __future__ import annotations

import math
import random
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Self

import can

from minitaur_hil.can.config import ImuConfig, MotorConfig, default_motor_configs
from minitaur_hil.can.devices import DeviceHost, EmulatedImu, EmulatedMotor, FrameEvent

_SUBSTEP_S = 0.0005
_MAX_CATCH_UP_S = 0.2


@dataclass
class JointTruth:
    """What one motor's calibration should find. Change fields only through ``BenchRig`` methods."""

    #: Joint → motor frame sign: +1 mounted as the robot convention expects, -1 flipped.
    direction: int = 1
    #: Raw reading (rad) at joint angle zero; the calibration's ``offset``.
    encoder_offset: float = 0.0
    #: Std (rad) of noise on the reported position.
    noise_std: float = 0.0
    #: Joint angle (rad, robot convention) and rate; moved by the motor or by ``pose()``.
    angle: float = math.pi / 2
    rate: float = 0.0
    #: A hand moving the leg at this rate (rad/s), whatever the motor does.
    hand_rate: float = 0.0
    #: The leg is jammed: it does not move at all.
    blocked: bool = False
    #: A hard stop (rad): the joint cannot open beyond this angle (a toe resting on the ground).
    stop_above: float = math.inf


@dataclass
class ImuTruth:
    """What the IMU calibration should find, and how the robot moves while it measures."""

    #: Roll/pitch (rad) the IMU reads with the robot level (its mounting tilt).
    roll_offset: float = 0.0
    pitch_offset: float = 0.0
    #: Gyro x/y bias (rad/s).
    roll_rate_bias: float = 0.0
    pitch_rate_bias: float = 0.0
    #: Std of white noise on angles (rad) and rates (rad/s).
    angle_noise_std: float = 0.0
    rate_noise_std: float = 0.0
    #: Robot rocking about its roll axis: amplitude (rad) at wobble_hz.
    wobble_rad: float = 0.0
    wobble_hz: float = 1.0
    #: A slow steady tilt about the roll axis (rad/s): a stand settling, a surface being levelled.
    tilt_rad_s: float = 0.0
    #: The device's orientation filter reports valid (False right after power-up).
    filter_valid: bool = True


@dataclass
class _Joint:
    truth: JointTruth
    inertia: float
    friction: float


@dataclass
class RigSettings:
    """Physical constants of the stand (one leg link per motor)."""

    inertia: float = 0.004  # kg·m², motor rotor + upper link
    friction: float = 0.08  # N·m·s/rad, viscous; no torque → the joint slows to rest
    motor_timeout_s: float = 0.025  # the STM32 firmware's command watchdog
    zero_silence_s: float = 1.0
    seed: int = 0
    motors: Sequence[MotorConfig] = field(default_factory=default_motor_configs)
    imu: ImuConfig = field(default_factory=ImuConfig)


class RigObserver:
    """A direction-check observer that looks at the rig's true joint angles (no operator needed)."""

    def __init__(self, rig: BenchRig, min_fraction: float = 0.3) -> None:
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


class BenchRig:
    """Device models + joint physics on a virtual bus; ``bus_spec`` is where a driver connects."""

    def __init__(self, settings: RigSettings | None = None) -> None:
        self.settings = settings or RigSettings()
        self.channel = f"calibration-rig-{uuid.uuid4().hex}"
        self.bus_spec = f"virtual:{self.channel}"
        self._rng = random.Random(self.settings.seed)
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._t_physics = 0.0
        # Device models are served in the motor frame; the bus side sees raw positions.
        self.motors = [
            EmulatedMotor(
                config,
                timeout_s=self.settings.motor_timeout_s,
                zero_silence_s=self.settings.zero_silence_s,
                clock=self.now,
            )
            for config in self.settings.motors
        ]
        self.imu_device = EmulatedImu(self.settings.imu)
        self.joints = {
            config.name: _Joint(JointTruth(), self.settings.inertia, self.settings.friction)
            for config in self.settings.motors
        }
        self.imu_truth = ImuTruth()
        self._imu_t0 = 0.0
        self._bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.host = DeviceHost(self._bus, self.motors, self.imu_device)
        self.host.on_after_frame(self._after_frame)
        self._publish()
        self.host.start()

    # -- what a test (or the demo) sets -------------------------------------------------------------------

    def now(self) -> float:
        """Rig time (s): wall clock since the rig started."""
        return time.monotonic() - self._t0

    def set_joint(
        self,
        name: str,
        *,
        direction: int | None = None,
        encoder_offset: float | None = None,
        noise_std: float | None = None,
        hand_rate: float | None = None,
        blocked: bool | None = None,
        stop_above: float | None = None,
    ) -> None:
        """Hide a mounting direction, encoder offset or encoder noise in motor ``name``; move or jam its leg."""
        with self._lock:
            truth = self.joints[name].truth
            if hand_rate is not None:
                truth.hand_rate = hand_rate
            if blocked is not None:
                truth.blocked = blocked
            if stop_above is not None:
                truth.stop_above = stop_above
            if direction is not None:
                if direction not in (1, -1):
                    raise ValueError("direction must be +1 or -1")
                truth.direction = direction
            if encoder_offset is not None:
                truth.encoder_offset = encoder_offset
            if noise_std is not None:
                truth.noise_std = noise_std
            motor = self.motors[self._index(name)]
            # reported = physics q - zero_offset with physics q = direction * angle.
            motor.zero_offset = -truth.encoder_offset
            self._publish_locked()

    def pose(self, angles: dict[str, float] | float) -> None:
        """The operator puts the joints at these angles (rad, robot convention) and lets go."""
        with self._lock:
            for name, joint in self.joints.items():
                value = angles if isinstance(angles, float | int) else angles.get(name)
                if value is not None:
                    joint.truth.angle = float(value)
                    joint.truth.rate = 0.0
            self._publish_locked()

    def set_imu(self, truth: ImuTruth) -> None:
        with self._lock:
            self.imu_truth = truth
            self._imu_t0 = self.now()
            self._publish_locked()

    def joint_angle(self, name: str) -> float:
        """The true joint angle (rad, robot convention): what an observer beside the robot sees."""
        with self._lock:
            return self.joints[name].truth.angle

    def motor(self, name: str) -> EmulatedMotor:
        return self.motors[self._index(name)]

    def enabled(self) -> dict[str, bool]:
        return {m.config.name: m.enabled for m in self.motors}

    # -- physics ------------------------------------------------------------------------------------------

    def _index(self, name: str) -> int:
        for i, motor in enumerate(self.motors):
            if motor.config.name == name:
                return i
        raise KeyError(f"no motor {name!r} on the rig")

    def _after_frame(self, event: FrameEvent) -> None:
        with self._lock:
            self._advance_locked()
            self._publish_locked()
        if event.full_set:
            self.host.send_imu()

    def _advance_locked(self) -> None:
        target = self.now()
        start = max(self._t_physics, target - _MAX_CATCH_UP_S)
        steps = int((target - start) / _SUBSTEP_S)
        for _ in range(steps):
            for motor in self.motors:
                joint = self.joints[motor.config.name]
                truth = joint.truth
                q_motor = truth.direction * truth.angle
                qd_motor = truth.direction * truth.rate
                tau = truth.direction * motor.torque(q_motor, qd_motor, _SUBSTEP_S)
                if truth.blocked:
                    truth.rate = 0.0
                elif truth.hand_rate:
                    truth.rate = truth.hand_rate
                else:
                    truth.rate += (tau - joint.friction * truth.rate) / joint.inertia * _SUBSTEP_S
                truth.angle += truth.rate * _SUBSTEP_S
                if truth.angle > truth.stop_above:
                    truth.angle, truth.rate = truth.stop_above, min(truth.rate, 0.0)
        self._t_physics = start + steps * _SUBSTEP_S

    def _publish(self) -> None:
        with self._lock:
            self._publish_locked()

    def _publish_locked(self) -> None:
        for motor in self.motors:
            truth = self.joints[motor.config.name].truth
            noise = self._rng.gauss(0.0, truth.noise_std) if truth.noise_std > 0 else 0.0
            motor.set_measured(truth.direction * truth.angle + noise, truth.direction * truth.rate, 0.0)
        t = self.now()
        imu = self.imu_truth
        omega = 2 * math.pi * imu.wobble_hz
        wobble = imu.wobble_rad * math.sin(omega * t) + imu.tilt_rad_s * (t - self._imu_t0)
        wobble_rate = imu.wobble_rad * omega * math.cos(omega * t) + imu.tilt_rad_s

        def noisy(std: float) -> float:
            return self._rng.gauss(0.0, std) if std > 0 else 0.0

        self.imu_device.set_measured(
            imu.roll_offset + wobble + noisy(imu.angle_noise_std),
            imu.pitch_offset + noisy(imu.angle_noise_std),
            imu.roll_rate_bias + wobble_rate + noisy(imu.rate_noise_std),
            imu.pitch_rate_bias + noisy(imu.rate_noise_std),
            t,
            filter_valid=imu.filter_valid,
        )

    # -- lifecycle ----------------------------------------------------------------------------------------

    def close(self) -> None:
        """Stop serving and close the rig's bus end. Idempotent."""
        self.host.close()
        self._bus.shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
