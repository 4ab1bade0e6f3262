"""The light rig: a robot on a stand built from the drivers' device models, with simple joint physics.

Eight ``EmulatedMotor`` controllers and an ``EmulatedImu`` are served by a ``DeviceHost`` on a private
virtual bus; each motor's firmware torque drives one free joint (inertia and viscous friction, no gravity:
the legs hang on a stand and stay where they are put while the motors are disabled). No physics engine: it
is what the commands that need no walking physics talk to when no robot is configured (``motors``, ``imu``,
``bus``, ``doctor``, ``calibrate``; ``minitaur_hil.target`` builds it), and the far end of the bus in the
driver, control-loop, SafeStop and calibration tests and ``scripts/bench_can.py`` / ``bench_loop.py``.

What the rig hides or does, per motor (:class:`JointTruth`, set with ``set_joint`` / ``pose``): the mounting
``direction`` and ``encoder_offset`` (the motor reports ``direction * joint + encoder_offset``; by default
the motor config's own, so a ``MotorBus`` on the same configs reads the true joint angle; the device model's
``zero_offset`` does the shift, so a firmware zero behaves as on the real motor), encoder noise, a hand
moving the leg, a jammed leg, a hard stop. For the IMU (:class:`ImuTruth`, ``set_imu``): the reading on a
level surface (mounting tilt), gyro bias, noise, a wobble, a slow tilt, a scripted roll, the filter flag.

Two clocks (:class:`RigSettings`):

* wall clock (``step_s=None``, the default): the host serves from its own thread (``start()``), and after
  every frame physics catches up with the wall clock in 1 ms sub-steps, so a commanded motion is followed
  as fast as the caller cycles the bus (also a ``MotorBus`` on a subset of the motors);
* lockstep (``step_s`` set): physics advances ``step_s`` per full set of commands (when the last motor's
  reply has been sent), deterministic. With ``threaded=False`` nothing serves by itself: pass
  ``after_send=rig.pump`` to the ``MotorBus`` to run devices and physics in the caller's thread.

Usage::

    with StandRig() as rig:                                   # wall clock, its own uuid-named channel
        with MotorBus(open_bus(rig.spec), rig.motor_configs, imu=Imu(), owns_bus=True) as motors:
            motors.enable(); motors.cycle([MotorCommand.hold(1.2, 5.0, 0.1)] * 8)
"""

from __future__ import annotations

import math
import random
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal, Self

import can

from minitaur_hil.can.config import ImuConfig, MotorConfig, default_motor_configs
from minitaur_hil.can.devices import DeviceHost, EmulatedImu, EmulatedMotor, Firmware, FrameEvent
from minitaur_hil.can.spec import open_bus

__all__ = ["ImuTruth", "JointTruth", "RigSettings", "StandRig"]

#: Physics sub-step (s).
SUBSTEP_S = 0.001
#: Wall clock: the most physics time one catch-up covers (s), after the host was held up.
MAX_CATCH_UP_S = 0.2
#: The start pose (rad, every joint): the emulator's start pose and the calibration reference pose.
START_POSE_RAD = math.pi / 2


@dataclass
class JointTruth:
    """One motor's joint as it really is. Change fields only through ``StandRig`` methods."""

    #: Joint → motor frame sign: +1 mounted as the robot convention expects, -1 flipped.
    direction: int = 1
    #: Raw reading (rad) at joint angle zero; the calibration's ``offset``.
    encoder_offset: float = 0.0
    #: Std (rad) of noise on the reported position.
    noise_std: float = 0.0
    #: Joint angle (rad, robot convention) and rate; moved by the motor or by ``pose()``.
    angle: float = START_POSE_RAD
    rate: float = 0.0
    #: A hand moving the leg at this rate (rad/s), whatever the motor does.
    hand_rate: float = 0.0
    #: The leg is jammed: it does not move at all.
    blocked: bool = False
    #: A hard stop (rad): the joint cannot open beyond this angle (a toe resting on the ground).
    stop_above: float = math.inf


@dataclass
class ImuTruth:
    """What the IMU reads, and how the robot moves while it is read."""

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
    #: Extra roll (rad) as a function of rig time (s): a test tilting the robot at a given moment.
    roll_at: Callable[[float], float] | None = None
    #: The device's orientation filter reports valid (False right after power-up).
    filter_valid: bool = True


@dataclass
class RigSettings:
    """The rig's devices, clock and the stand's physical constants (one leg link per motor)."""

    motors: Sequence[MotorConfig] = field(default_factory=default_motor_configs)
    imu: ImuConfig = field(default_factory=ImuConfig)
    #: Lockstep: physics time per full command set (s). None: follow the wall clock.
    step_s: float | None = None
    #: Serve from the host's thread after ``start()``; False: the caller pumps (``after_send=rig.pump``).
    threaded: bool = True
    #: False: no dynamics, no IMU frames unless ``host.send_imu()`` is called; the test sets what the
    #: devices measure (``motor.set_measured``, ``imu.set_measured``).
    physics: bool = True
    #: Every joint's start angle (rad, robot convention), or one per motor.
    pose: float | Sequence[float] = START_POSE_RAD
    inertia: float = 0.004  # kg·m², motor rotor + upper link
    friction: float = 0.08  # N·m·s/rad, viscous; no torque → the joint slows to rest
    firmware: Firmware = "stm32"
    motor_timeout_s: float = 0.025  # the STM32 firmware's command watchdog
    #: How long an STM32-profile motor stays silent after a set-zero (flash write), s.
    zero_silence_s: float = 1.0
    #: Seed of the encoder and IMU noise.
    seed: int = 0
    #: ``virtual`` (python-can) or ``inproc`` (no per-frame deep copy); the channel is uuid-named unless given.
    transport: Literal["virtual", "inproc"] = "virtual"
    channel: str | None = None


@dataclass
class _Joint:
    truth: JointTruth
    tau: float = 0.0


class StandRig:
    """Device models + joint physics on a virtual bus; ``spec`` is where a driver connects."""

    def __init__(self, settings: RigSettings | None = None) -> None:
        self.settings = s = settings or RigSettings()
        self.channel = s.channel or f"stand-rig-{uuid.uuid4().hex}"
        self.spec = f"{s.transport}:{self.channel}"
        self.motor_configs = list(s.motors)
        self._rng = random.Random(s.seed)
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        #: Physics time (s): sim time in lockstep, wall time since the start otherwise.
        self._t_physics = 0.0
        self.motors = [
            EmulatedMotor(
                config,
                firmware=s.firmware,
                timeout_s=s.motor_timeout_s,
                zero_silence_s=s.zero_silence_s,
                clock=self.now,
            )
            for config in self.motor_configs
        ]
        self.imu = EmulatedImu(s.imu)
        poses = [float(s.pose)] * len(self.motors) if isinstance(s.pose, float | int) else list(s.pose)
        if len(poses) != len(self.motors):
            raise ValueError(f"pose: {len(self.motors)} angles needed, got {len(poses)}")
        self.joints = {
            config.name: _Joint(JointTruth(direction=config.direction, encoder_offset=config.offset, angle=q))
            for config, q in zip(self.motor_configs, poses, strict=True)
        }
        for motor, config in zip(self.motors, self.motor_configs, strict=True):
            motor.zero_offset = -config.offset  # reported = physics q - zero_offset, physics q = d * angle
        self.imu_truth = ImuTruth()
        self._imu_t0 = 0.0
        #: The rig's own end of the bus (the devices' side).
        self.bus: can.BusABC = open_bus(self.spec)
        self.host = DeviceHost(self.bus, self.motors, self.imu)
        if s.physics:
            self.host.on_after_frame(self._after_frame)
        self._publish()
        self._started = self._closed = False
        self._stream_stop = threading.Event()
        self._stream: threading.Thread | None = None

    # -- what a test (or a command's demo options) sets ---------------------------------------------------

    def now(self) -> float:
        """Rig time (s): sim time in lockstep, else the wall clock since the rig was built."""
        if self.settings.step_s is not None:
            return self._t_physics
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
        if direction is not None and direction not in (1, -1):
            raise ValueError("direction must be +1 or -1")
        with self._lock:
            truth = self.joints[name].truth
            if hand_rate is not None:
                truth.hand_rate = hand_rate
            if blocked is not None:
                truth.blocked = blocked
            if stop_above is not None:
                truth.stop_above = stop_above
            if direction is not None:
                truth.direction = direction
            if encoder_offset is not None:
                truth.encoder_offset = encoder_offset
            if noise_std is not None:
                truth.noise_std = noise_std
            self.motor(name).zero_offset = -truth.encoder_offset
            self._publish_locked()

    def pose(self, angles: Mapping[str, float] | float) -> None:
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

    @property
    def directions(self) -> list[int]:
        """The true mounting direction of every motor, in bus order."""
        return [self.joints[c.name].truth.direction for c in self.motor_configs]

    @property
    def positions(self) -> list[float]:
        """Every motor's angle on the motor side before its encoder zero (rad): ``direction * joint``."""
        with self._lock:
            return [j.truth.direction * j.truth.angle for j in self.joints.values()]

    def motor(self, name: str) -> EmulatedMotor:
        for motor in self.motors:
            if motor.config.name == name:
                return motor
        raise KeyError(f"no motor {name!r} on the rig")

    def enabled(self) -> dict[str, bool]:
        return {m.config.name: m.enabled for m in self.motors}

    def any_enabled(self) -> bool:
        return any(m.enabled for m in self.motors)

    # -- physics ------------------------------------------------------------------------------------------

    def _after_frame(self, event: FrameEvent) -> None:
        lockstep = self.settings.step_s is not None
        if lockstep and not event.full_set:
            return
        with self._lock:
            if self.settings.step_s is not None:
                self._advance_locked(self.settings.step_s)
            else:
                target = self.now()
                start = max(self._t_physics, target - MAX_CATCH_UP_S)
                steps = int((target - start) / SUBSTEP_S)
                self._t_physics = start
                if steps:
                    self._advance_locked(steps * SUBSTEP_S, steps)
            self._publish_locked()
        if event.full_set:
            self.host.send_imu()

    def _advance_locked(self, dt: float, steps: int | None = None) -> None:
        n = steps if steps is not None else max(1, round(dt / SUBSTEP_S))
        h = dt / n
        inertia, friction = self.settings.inertia, self.settings.friction
        for _ in range(n):
            for motor in self.motors:
                joint = self.joints[motor.config.name]
                truth = joint.truth
                d = truth.direction
                tau_motor = motor.torque(d * truth.angle, d * truth.rate, h)
                joint.tau = tau_motor
                if truth.blocked:
                    truth.rate = 0.0
                elif truth.hand_rate:
                    truth.rate = truth.hand_rate
                else:
                    truth.rate += (d * tau_motor - friction * truth.rate) / inertia * h
                truth.angle += truth.rate * h
                if truth.angle > truth.stop_above:
                    truth.angle, truth.rate = truth.stop_above, min(truth.rate, 0.0)
        self._t_physics += dt

    def pump(self) -> None:
        """Serve every frame waiting (``threaded=False``): pass it as the ``MotorBus``'s ``after_send``."""
        self.host.poll(0.0)

    def _publish(self) -> None:
        with self._lock:
            self._publish_locked()

    def _noise(self, std: float) -> float:
        return self._rng.gauss(0.0, std) if std > 0 else 0.0

    def _publish_locked(self) -> None:
        for motor in self.motors:
            joint = self.joints[motor.config.name]
            truth = joint.truth
            tau = joint.tau if motor.enabled else 0.0
            motor.set_measured(
                truth.direction * truth.angle + self._noise(truth.noise_std),
                truth.direction * truth.rate,
                tau,
                30.0 + 0.5 * abs(tau),
            )
        self._publish_imu_locked()

    def _publish_imu_locked(self) -> None:
        t = self.now()
        imu = self.imu_truth
        omega = 2 * math.pi * imu.wobble_hz
        roll = imu.wobble_rad * math.sin(omega * t) + imu.tilt_rad_s * (t - self._imu_t0)
        if imu.roll_at is not None:
            roll += imu.roll_at(t)
        roll_rate = imu.wobble_rad * omega * math.cos(omega * t) + imu.tilt_rad_s
        self.imu.set_measured(
            imu.roll_offset + roll + self._noise(imu.angle_noise_std),
            imu.pitch_offset + self._noise(imu.angle_noise_std),
            imu.roll_rate_bias + roll_rate + self._noise(imu.rate_noise_std),
            imu.pitch_rate_bias + self._noise(imu.rate_noise_std),
            t,
            filter_valid=imu.filter_valid,
        )

    def start_imu_stream(self, rate_hz: float) -> None:
        """Publish IMU samples at ``rate_hz`` from a thread, as a free-running device does (wall clock)."""
        if self._stream is not None or rate_hz <= 0:
            return

        def run() -> None:
            while not self._stream_stop.wait(1.0 / rate_hz):
                if self.settings.physics:
                    with self._lock:
                        self._publish_imu_locked()
                self.host.send_imu()

        self._stream = threading.Thread(target=run, name="rig-imu", daemon=True)
        self._stream.start()

    # -- lifecycle ----------------------------------------------------------------------------------------

    def start(self) -> Self:
        """Serve from the host's thread (``threaded``); idempotent."""
        if self.settings.threaded and not self._started:
            self._started = True
            self.host.start()
        return self

    def close(self) -> None:
        """Stop serving and close the rig's bus end. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stream_stop.set()
        if self._stream is not None:
            self._stream.join(timeout=2.0)
        self.host.close()
        self.bus.shutdown()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
