"""Calibrating the pybullet emulator: the robot on a stand, a ground-truth observer, an IMU with bias.

The emulator already takes per-motor encoder offsets and directions: its controllers report
``motor = direction * joint + offset`` of the ``MotorConfig``s in ``EmulatorConfig.motors``, so a test hides a
calibration by giving it other configs than the calibration assumes. What it lacks for calibration, added here
as thin adapters until the emulator grows them (see the calibration report):

- ``mount_on_stand``: a fixed constraint holding the base where it stands, toes resting on the ground, so
  that with the motors disabled the legs keep their pose (on the real robot: a stand and the operator's
  hands). Uses the world's pybullet client (``MinitaurWorld`` has no public accessor for it).
- ``EmulatorObserver``: the direction check's observer reading the true joint angles of the physics.
- ``BiasedImu``: an ``EmulatedImu`` that adds a mounting tilt and a gyro bias to what physics measures;
  ``install_imu_bias`` swaps it in before ``Emulator.start()`` (the emulator has no IMU-bias setting).

Needs the ``sim`` extra (pybullet); nothing here is imported by the robot-side code.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from minitaur_hil.calibration.bench_rig import observed_sign
from minitaur_hil.can.devices import EmulatedImu

if TYPE_CHECKING:
    from minitaur_hil.emulator import Emulator


def mount_on_stand(emulator: Emulator) -> tuple[float, float, float]:
    """Fix the base to the world at its current pose; return that position (m).

    Call it after ``start()`` and before the first bus cycle (physics must not be stepping).
    """
    import pybullet as pb

    world = emulator.world
    client: int = world._client  # no public accessor; see the module docstring
    position, orientation = world.base_pose()
    pb.createConstraint(
        world.robot,
        -1,
        -1,
        -1,
        pb.JOINT_FIXED,
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        position,
        childFrameOrientation=orientation,
        physicsClientId=client,
    )
    return (float(position[0]), float(position[1]), float(position[2]))


def true_joint_angles(emulator: Emulator) -> dict[str, float]:
    """The physics' joint angles (rad, robot convention) by motor name."""
    q = emulator.world.q.copy()
    return {m.name: float(q[i]) for i, m in enumerate(emulator.config.motors)}


class EmulatorObserver:
    """Direction-check observer: compares the physics' joint angle before and after the motion."""

    def __init__(self, emulator: Emulator, min_fraction: float = 0.3) -> None:
        self.emulator = emulator
        self.min_fraction = min_fraction
        self._before: dict[str, tuple[float, float]] = {}

    def before(self, motor: str, expectation: str, step_rad: float) -> None:
        del expectation
        self._before[motor] = (true_joint_angles(self.emulator)[motor], step_rad)

    def after(self, motor: str) -> int:
        start, step = self._before.pop(motor)
        return observed_sign(true_joint_angles(self.emulator)[motor] - start, step, self.min_fraction)


class BiasedImu(EmulatedImu):
    """An emulated IMU mounted tilted and with gyro bias: what calibrate imu must find."""

    def __init__(
        self,
        base: EmulatedImu,
        *,
        roll_offset: float = 0.0,
        pitch_offset: float = 0.0,
        roll_rate_bias: float = 0.0,
        pitch_rate_bias: float = 0.0,
    ) -> None:
        super().__init__(base.config)
        self.roll_offset, self.pitch_offset = roll_offset, pitch_offset
        self.roll_rate_bias, self.pitch_rate_bias = roll_rate_bias, pitch_rate_bias

    def set_measured(
        self, roll: float, pitch: float, roll_rate: float, pitch_rate: float, t_sample: float, **kwargs: Any
    ) -> None:
        super().set_measured(
            roll + self.roll_offset,
            pitch + self.pitch_offset,
            roll_rate + self.roll_rate_bias,
            pitch_rate + self.pitch_rate_bias,
            t_sample,
            **kwargs,
        )


def install_imu_bias(emulator: Emulator, **bias: float) -> BiasedImu:
    """Replace the emulator's IMU by a ``BiasedImu`` (before ``start()``, which hands it to the CAN host)."""
    imu = BiasedImu(emulator.imu, **bias)
    emulator.imu = imu
    return imu
