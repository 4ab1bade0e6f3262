"""The pybullet Minitaur: world, closed-chain legs, DC-motor model, latency, pushes.

Conventions (``docs/reference/minitaur_sim.md`` §3–5):

* Motor order FL-L, FL-R, BL-L, BL-R, FR-L, FR-R, BR-L, BR-R (pybullet joints 14, 17, 20, 23, 4, 1, 10, 7);
  the left motors are negated. Every angle, velocity and torque this class takes or returns is in the
  direction-corrected **joint frame** (``q_joint = direction · q_pybullet``), the frame the policy sees.
  The encoder frame of each emulated MIT controller (its own direction and zero offset) is the assembler's
  business, not this module's.
* Closed-chain five-bar legs: one point-to-point constraint per leg between the two lower legs at the toe;
  pybullet's default velocity motors disabled on all 16 revolute joints; torques go in by TORQUE_CONTROL.
* Reset: motors at ±π/2, knees at ±2.1834 rad, then a settle phase that holds π/2 for 100 sim steps and then
  ``settle_angles`` for ``settle_s`` seconds with the reactive env's gains (kp 1.0, kd 0.015 in PWM units).

The hot path is :meth:`MinitaurWorld.step`: per sim step one ``getJointStates`` call, a handful of numpy
operations on length-8 arrays, one ``setJointMotorControlArray`` and ``stepSimulation``.

A state that turns NaN or infinite (a solver blow-up, an absurd force) stops the world: :meth:`step` raises
:class:`PhysicsBlowUpError` at the sim step it happened and on every call after, until :meth:`reset`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Self

import numpy as np
import pybullet as pb
import pybullet_data

from minitaur_hil.emulator.latency import HISTORY, delay_in_steps, interpolate
from minitaur_hil.emulator.motor_model import (
    RESISTANCE_OHM,
    DcMotorModel,
    FloatArray,
    OverheatGuard,
    pwm_gain_to_mit,
)
from minitaur_hil.emulator.randomization import PhysicsVariation
from minitaur_hil.emulator.terrain import TerrainSpec, build_terrain

LEG_NAMES = ("front_left", "back_left", "front_right", "back_right")
MOTOR_NAMES = ("FL-L", "FL-R", "BL-L", "BL-R", "FR-L", "FR-R", "BR-L", "BR-R")
MOTOR_DIRECTION = np.array([-1.0, -1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 1.0])
_DIRECTION_LIST = MOTOR_DIRECTION.tolist()
KNEE_ANGLE_RAD = -2.1834
TOE_PIVOT_RIGHT = (0.0, 0.005, 0.2)
TOE_PIVOT_LEFT = (0.0, 0.01, 0.2)
SPAWN_HEIGHT_M = 0.2
_CHASSIS_LINKS = (0, 13)  # chassis_right, chassis_left: fixed to the base
SETTLE_GAINS_PWM = (1.0, 0.015)
# First-order winding temperature: I²R heating, 2 K/W to ambient, 60 J/K (≈ 2 min time constant).
_THERMAL_RESISTANCE = 2.0
_THERMAL_CAPACITY = 60.0


class PhysicsBlowUpError(RuntimeError):
    """The simulated state is no longer finite; nothing steps until :meth:`MinitaurWorld.reset`."""


@dataclass
class WorldConfig:
    """Physics settings; the defaults are the Learning-to-Walk set-up (1 kHz, 15 solver iterations)."""

    sim_dt_s: float = 0.001
    solver_iterations: int = 15
    gravity: float = 9.81
    self_collision: bool = True
    terrain: TerrainSpec = field(default_factory=TerrainSpec)
    settle_angles: tuple[float, ...] = (math.pi / 2.0,) * 8
    settle_s: float = 0.5
    overheat_protection: bool = False
    ambient_temperature_c: float = 25.0
    gui: bool = False
    #: After each reset, hold the robot still in its start pose until a motor is enabled (see :attr:`held`).
    held_until_enabled: bool = False


class MinitaurWorld:
    """One pybullet client holding the ground, the terrain and the Minitaur."""

    def __init__(self, config: WorldConfig | None = None) -> None:
        self.config = config or WorldConfig()
        self._client = pb.connect(pb.GUI if self.config.gui else pb.DIRECT)
        self.motor = DcMotorModel()
        self.variation = PhysicsVariation()
        self.sim_time = 0.0
        self.steps = 0
        self.robot = -1
        self._motor_ids: list[int] = []
        self._knee_ids: list[int] = []
        # Commands (joint frame, MIT units), written by the owner between steps.
        self.q_des = np.zeros(8)
        self.qd_des = np.zeros(8)
        self.kp = np.zeros(8)
        self.kd = np.zeros(8)
        self.tau_ff = np.zeros(8)
        self.enabled = np.zeros(8)
        # Latest true state and what the drive reports.
        self.q = np.zeros(8)
        self.qd = np.zeros(8)
        self.tau_applied = np.zeros(8)
        self.tau_observed = np.zeros(8)
        self._temperature = [self.config.ambient_temperature_c] * 8
        self._heat_elapsed_s = 0.0
        # Ring buffers (one entry per sim step) of joint angles, velocities and IMU readings, as lists.
        self._hist_q: list[list[float]] = [[0.0] * 8] * HISTORY
        self._hist_qd: list[list[float]] = [[0.0] * 8] * HISTORY
        self._hist_imu: list[tuple[float, float, float, float]] = [(0.0, 0.0, 0.0, 0.0)] * HISTORY
        self._hist_i = 0
        self._obs_delay = (0, 0.0)
        self._pd_delay = (0, 0.0)
        self._push_force = (0.0, 0.0, 0.0)
        self._push_left = 0
        self._i2_sum = [0.0] * 8
        self._i2_n = 0
        self.overheat = OverheatGuard(self.config.sim_dt_s)
        self.ground_height = 0.0
        #: Why the world stopped (a :class:`PhysicsBlowUpError` message), or None while its state is finite.
        self.blown_up: str | None = None
        self._settle_angles = self.config.settle_angles
        #: Held in the start pose, as an operator holds a robot that is switched off: time runs, nothing moves.
        #: Set by a reset (with ``held_until_enabled``), let go when any motor is enabled; a robot that is then
        #: disabled again falls as it would, until the next reset puts it back.
        self.held = False

    # ---------------------------------------------------------------- building and resetting

    def reset(
        self,
        variation: PhysicsVariation | None = None,
        rng: np.random.Generator | None = None,
        settle_angles: tuple[float, ...] | None = None,
    ) -> None:
        """Hard reset: rebuild the world (exactly repeatable), apply ``variation``, then settle (at
        ``settle_angles``, default the config's: a start pose that differs is a start that differs)."""
        self._settle_angles = settle_angles if settle_angles is not None else self.config.settle_angles
        c = self._client
        self.variation = variation or PhysicsVariation()
        self.blown_up = None
        pb.resetSimulation(physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=self.config.sim_dt_s,
            numSolverIterations=self.config.solver_iterations,
            enableConeFriction=0,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        pb.setGravity(0.0, 0.0, -self.config.gravity, physicsClientId=c)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        if self.config.gui:
            pb.configureDebugVisualizer(pb.COV_ENABLE_RENDERING, 0, physicsClientId=c)
        plane = pb.loadURDF("plane.urdf", physicsClientId=c)
        pb.changeDynamics(plane, -1, lateralFriction=1.0, physicsClientId=c)
        self.ground_height = build_terrain(c, self.config.terrain, rng or np.random.default_rng(0))
        flags = pb.URDF_USE_SELF_COLLISION if self.config.self_collision else 0
        self.robot = pb.loadURDF(
            "quadruped/minitaur.urdf",
            [0.0, 0.0, self.ground_height + SPAWN_HEIGHT_M],
            flags=flags,
            physicsClientId=c,
        )
        names = {
            pb.getJointInfo(self.robot, j, physicsClientId=c)[1].decode(): j
            for j in range(pb.getNumJoints(self.robot, physicsClientId=c))
        }
        self._motor_ids = [names[f"motor_{leg}{side}_joint"] for leg in LEG_NAMES for side in "LR"]
        self._knee_ids = [names[f"knee_{leg}{side}_link"] for leg in LEG_NAMES for side in "LR"]
        self._apply_variation(self.variation)
        if self.config.self_collision:
            self._filter_mounted_contacts()
        for i, (m, k) in enumerate(zip(self._motor_ids, self._knee_ids, strict=True)):
            d = MOTOR_DIRECTION[i]
            pb.resetJointState(self.robot, m, d * math.pi / 2.0, 0.0, physicsClientId=c)
            pb.resetJointState(self.robot, k, d * KNEE_ANGLE_RAD, 0.0, physicsClientId=c)
        for leg in range(4):
            pb.createConstraint(
                self.robot,
                self._knee_ids[2 * leg + 1],
                self.robot,
                self._knee_ids[2 * leg],
                pb.JOINT_POINT2POINT,
                [0, 0, 0],
                TOE_PIVOT_RIGHT,
                TOE_PIVOT_LEFT,
                physicsClientId=c,
            )
        # Disable pybullet's default velocity motors: the knees are passive, the motors torque-driven.
        all_joints = self._motor_ids + self._knee_ids
        pb.setJointMotorControlArray(
            self.robot,
            all_joints,
            pb.VELOCITY_CONTROL,
            targetVelocities=[0.0] * 16,
            forces=[0.0] * 16,
            physicsClientId=c,
        )
        for link in [-1, *range(pb.getNumJoints(self.robot, physicsClientId=c))]:
            pb.changeDynamics(self.robot, link, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
        if self.config.gui:
            pb.configureDebugVisualizer(pb.COV_ENABLE_RENDERING, 1, physicsClientId=c)
        self.sim_time = 0.0
        self.steps = 0
        self._push_left = 0
        self.overheat.reset()
        self._temperature = [self.config.ambient_temperature_c] * 8
        self._i2_sum[:] = [0.0] * 8
        self._i2_n = 0
        self._heat_elapsed_s = 0.0
        self._set_latencies(self.variation.observation_latency_s, self.variation.pd_latency_s)
        self._read_state()
        self._hist_q = [self.q.tolist()] * HISTORY
        self._hist_qd = [self.qd.tolist()] * HISTORY
        self._hist_imu = [self.imu()] * HISTORY
        self._settle()
        if self.config.held_until_enabled:
            self._take_hold()

    def _take_hold(self) -> None:
        """Stop the robot where the settle left it (zero velocities), so the hold starts from rest."""
        c = self._client
        pb.resetBaseVelocity(self.robot, [0.0] * 3, [0.0] * 3, physicsClientId=c)
        for m, k in zip(self._motor_ids, self._knee_ids, strict=True):
            for joint in (m, k):
                angle = pb.getJointState(self.robot, joint, physicsClientId=c)[0]
                pb.resetJointState(self.robot, joint, angle, 0.0, physicsClientId=c)
        self._read_state()
        self._hist_q = [self.q.tolist()] * HISTORY
        self._hist_qd = [self.qd.tolist()] * HISTORY
        self._hist_imu = [self.imu()] * HISTORY
        self.tau_applied = np.zeros(8)
        self.tau_observed = np.zeros(8)
        self.held = True

    def _filter_mounted_contacts(self) -> None:
        """Drop self-collision pairs that touch by construction: each motor housing on the chassis, and the
        two lower legs of a leg, pinned together at the toe. Their permanent contacts are artefacts that cost
        a third of the sim step; legs against the body and against each other still collide."""
        c, r = self._client, self.robot
        for m in self._motor_ids:
            for chassis in (-1, *_CHASSIS_LINKS):
                pb.setCollisionFilterPair(r, r, chassis, m, 0, physicsClientId=c)
        for leg in range(4):
            pb.setCollisionFilterPair(
                r, r, self._knee_ids[2 * leg], self._knee_ids[2 * leg + 1], 0, physicsClientId=c
            )

    def _apply_variation(self, v: PhysicsVariation) -> None:
        c = self._client
        if v.base_mass_scale != 1.0:
            m = pb.getDynamicsInfo(self.robot, -1, physicsClientId=c)[0]
            pb.changeDynamics(self.robot, -1, mass=m * v.base_mass_scale, physicsClientId=c)
        if v.leg_mass_scale != 1.0:
            for link in range(pb.getNumJoints(self.robot, physicsClientId=c)):
                m = pb.getDynamicsInfo(self.robot, link, physicsClientId=c)[0]
                if m > 0.0 and link not in _CHASSIS_LINKS:  # the chassis halves are part of the base
                    pb.changeDynamics(self.robot, link, mass=m * v.leg_mass_scale, physicsClientId=c)
        for k in self._knee_ids:  # the lower legs carry the toes
            pb.changeDynamics(self.robot, k, lateralFriction=v.foot_friction, physicsClientId=c)
        self.motor.set_parameters(v.motor)

    def _set_latencies(self, observation_s: float, pd_s: float) -> None:
        self._obs_delay = delay_in_steps(observation_s, self.config.sim_dt_s, HISTORY)
        self._pd_delay = delay_in_steps(pd_s, self.config.sim_dt_s, HISTORY)

    def _settle(self) -> None:
        kp, kd = (pwm_gain_to_mit(g) for g in SETTLE_GAINS_PWM)
        self.command(
            np.full(8, math.pi / 2.0), np.zeros(8), np.full(8, kp), np.full(8, kd), np.zeros(8), np.ones(8)
        )
        self.step(100)
        if self.config.settle_s > 0.0:
            self.q_des[:] = self._settle_angles
            self.step(round(self.config.settle_s / self.config.sim_dt_s))
        self.command(self.q, np.zeros(8), np.zeros(8), np.zeros(8), np.zeros(8), np.zeros(8))
        self.sim_time = 0.0
        self.steps = 0

    # ---------------------------------------------------------------- commands and stepping

    def command(
        self,
        q_des: FloatArray,
        qd_des: FloatArray,
        kp: FloatArray,
        kd: FloatArray,
        tau_ff: FloatArray,
        enabled: FloatArray,
    ) -> None:
        """Set the MIT impedance command of all 8 motors (joint frame; N·m/rad, N·m·s/rad, N·m)."""
        self.q_des[:] = q_des
        self.qd_des[:] = qd_des
        self.kp[:] = kp
        self.kd[:] = kd
        self.tau_ff[:] = tau_ff
        self.enabled[:] = enabled

    def push(self, force_n: tuple[float, float, float], duration_s: float) -> None:
        """Apply a world-frame force (N) at the base COM for ``duration_s`` from now."""
        self._push_force = force_n
        self._push_left = round(duration_s / self.config.sim_dt_s)

    def step(self, n: int) -> None:
        """Advance ``n`` sim steps under the current commands."""
        if self.blown_up is not None:
            raise PhysicsBlowUpError(self.blown_up)
        if n <= 0:
            return
        if self.held:
            if not self.enabled.any():
                self._push_left = 0  # a push on a robot held in someone's hands moves nothing
                self.steps += n
                self.sim_time = self.steps * self.config.sim_dt_s
                self._i2_n += n  # no current flows: the windings cool toward ambient
                self._heat_elapsed_s += n * self.config.sim_dt_s
                return
            self.held = False  # switched on: the operator lets go
        c, robot, ids = self._client, self.robot, self._motor_ids
        direction = _DIRECTION_LIST
        hist_q, hist_qd, hist_imu = self._hist_q, self._hist_qd, self._hist_imu
        pd_k, pd_f = self._pd_delay
        delayed_pd = pd_k != 0 or pd_f != 0.0
        record_imu = self._obs_delay != (0, 0.0)
        torques = self.motor.torques_list
        q_des, qd_des = self.q_des.tolist(), self.qd_des.tolist()
        kp, kd, tau_ff, enabled = (
            self.kp.tolist(),
            self.kd.tolist(),
            self.tau_ff.tolist(),
            self.enabled.tolist(),
        )
        i2 = self._i2_sum
        overheat = self.config.overheat_protection
        get_states, set_array, step_sim = pb.getJointStates, pb.setJointMotorControlArray, pb.stepSimulation
        torque_mode = pb.TORQUE_CONTROL
        i = self._hist_i
        # hist[i] is always the current state: read once after each stepSimulation, used by the next sim
        # step's PD (delayed by pd_latency) and for back-EMF (undelayed).
        q, qd = hist_q[i], hist_qd[i]
        tau: list[float] = []
        observed: list[float] = []
        for k in range(n):
            if delayed_pd:
                q_pd = interpolate(hist_q, i - pd_k, pd_f)
                qd_pd = interpolate(hist_qd, i - pd_k, pd_f)
            else:
                q_pd, qd_pd = q, qd
            tau, observed, current = torques(q_pd, qd_pd, qd, q_des, qd_des, kp, kd, tau_ff, enabled)
            if overheat:
                tau = self.overheat.apply(tau)
            for j in range(8):
                i2[j] += current[j] * current[j]
            set_array(
                robot,
                ids,
                torque_mode,
                forces=[t * d for t, d in zip(tau, direction, strict=True)],
                physicsClientId=c,
            )
            if self._push_left > 0:
                self._push_left -= 1
                pos = pb.getBasePositionAndOrientation(robot, physicsClientId=c)[0]
                pb.applyExternalForce(robot, -1, self._push_force, pos, pb.WORLD_FRAME, physicsClientId=c)
            step_sim(physicsClientId=c)
            states = get_states(robot, ids, physicsClientId=c)
            q = [s[0] * d for s, d in zip(states, direction, strict=True)]
            qd = [s[1] * d for s, d in zip(states, direction, strict=True)]
            # One sum per step: NaN or inf anywhere poisons it, and the motor kernel cannot take either.
            if not math.isfinite(sum(q) + sum(qd)):
                self.blown_up = (
                    f"non-finite joint state after sim step {self.steps + k + 1} "
                    f"(t = {(self.steps + k + 1) * self.config.sim_dt_s:.3f} s): q {q}, qd {qd}"
                )
                raise PhysicsBlowUpError(self.blown_up)
            i = (i + 1) % HISTORY
            hist_q[i] = q
            hist_qd[i] = qd
            if record_imu:
                hist_imu[i] = self.imu()
        self._hist_i = i
        self._i2_n += n
        self.steps += n
        self.sim_time = self.steps * self.config.sim_dt_s
        self.q, self.qd = np.array(q), np.array(qd)
        self.tau_applied = np.array(tau)
        self.tau_observed = np.array(observed)
        self._heat_elapsed_s += n * self.config.sim_dt_s

    def check_finite(self) -> None:
        """Raise :class:`PhysicsBlowUpError` (and stop the world) if the base pose or velocity is not finite: the
        base can go first, a step before the joints that :meth:`step` watches."""
        if self.blown_up is not None:
            raise PhysicsBlowUpError(self.blown_up)
        c = self._client
        pos, orn = pb.getBasePositionAndOrientation(self.robot, physicsClientId=c)
        lin, ang = pb.getBaseVelocity(self.robot, physicsClientId=c)
        if not math.isfinite(sum(pos) + sum(orn) + sum(lin) + sum(ang)):
            self.blown_up = (
                f"non-finite base state at sim step {self.steps} (t = {self.sim_time:.3f} s): "
                f"position {pos}, orientation {orn}, velocity {lin}, angular velocity {ang}"
            )
            raise PhysicsBlowUpError(self.blown_up)

    @property
    def temperature_c(self) -> FloatArray:
        """Winding temperatures (°C): first-order I²R heating, integrated lazily over the steps since the
        last read (the time constant is minutes, so one Euler step per read is exact enough)."""
        if self._i2_n:
            ambient, elapsed = self.config.ambient_temperature_c, self._heat_elapsed_s
            for j in range(8):
                heat_w = self._i2_sum[j] / self._i2_n * RESISTANCE_OHM
                loss_w = (self._temperature[j] - ambient) / _THERMAL_RESISTANCE
                self._temperature[j] += elapsed * (heat_w - loss_w) / _THERMAL_CAPACITY
            self._i2_sum[:] = [0.0] * 8
            self._i2_n = 0
            self._heat_elapsed_s = 0.0
        return np.array(self._temperature)

    def _read_state(self) -> None:
        states = pb.getJointStates(self.robot, self._motor_ids, physicsClientId=self._client)
        self.q = np.array([s[0] for s in states]) * MOTOR_DIRECTION
        self.qd = np.array([s[1] for s in states]) * MOTOR_DIRECTION

    # ---------------------------------------------------------------- sensing

    def observed_motors(self) -> tuple[FloatArray, FloatArray]:
        """Motor angles and velocities (joint frame) as the sensors see them, ``observation_latency`` ago."""
        k, f = self._obs_delay
        if k == 0 and f == 0.0:
            return self.q.copy(), self.qd.copy()
        i = self._hist_i
        return np.array(interpolate(self._hist_q, i - k, f)), np.array(interpolate(self._hist_qd, i - k, f))

    def observed_imu(self) -> tuple[float, float, float, float]:
        """:meth:`imu` as the sensor reports it, ``observation_latency`` ago."""
        k, f = self._obs_delay
        if k == 0 and f == 0.0:
            return self.imu()
        i = self._hist_i
        a, b = self._hist_imu[(i - k) % HISTORY], self._hist_imu[(i - k - 1) % HISTORY]
        return (
            a[0] + f * (b[0] - a[0]),
            a[1] + f * (b[1] - a[1]),
            a[2] + f * (b[2] - a[2]),
            a[3] + f * (b[3] - a[3]),
        )

    def base_pose(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """Base position (m, world Z-up) and orientation quaternion (x, y, z, w)."""
        pos, orn = pb.getBasePositionAndOrientation(self.robot, physicsClientId=self._client)
        return pos, orn

    def imu(self) -> tuple[float, float, float, float]:
        """Roll, pitch (rad) and body-frame roll rate, pitch rate (rad/s) of the base, as a gyro measures."""
        c = self._client
        _, orn = pb.getBasePositionAndOrientation(self.robot, physicsClientId=c)
        _, w = pb.getBaseVelocity(self.robot, physicsClientId=c)
        roll, pitch, _ = pb.getEulerFromQuaternion(orn, physicsClientId=c)
        r = pb.getMatrixFromQuaternion(orn, physicsClientId=c)  # row-major world-from-body
        # body rates = Rᵀ·ω_world (pybullet reports the base angular velocity in the world frame)
        wx = r[0] * w[0] + r[3] * w[1] + r[6] * w[2]
        wy = r[1] * w[0] + r[4] * w[1] + r[7] * w[2]
        return roll, pitch, wx, wy

    def follow_camera(self) -> None:
        """GUI only: keep the debug camera on the robot."""
        if self.config.gui:
            pos, _ = self.base_pose()
            pb.resetDebugVisualizerCamera(1.0, 40.0, -25.0, pos, physicsClientId=self._client)

    def base_velocity(self) -> tuple[float, float, float]:
        lin, _ = pb.getBaseVelocity(self.robot, physicsClientId=self._client)
        return (float(lin[0]), float(lin[1]), float(lin[2]))

    def leg_link_points(self) -> tuple[FloatArray, FloatArray]:
        """The knees (8, 3; motor order) and toes (4, 3; FL, BL, FR, BR: the midpoint of each toe's two
        constraint pivots) where the physics has them, world frame, m: what the legs' forward kinematics must
        reproduce from the base pose and the motor angles."""
        c = self._client
        knees = np.array(
            [
                pb.getLinkState(self.robot, k, computeForwardKinematics=1, physicsClientId=c)[4]
                for k in self._knee_ids
            ]
        )
        toes = np.array([np.mean(self._toe_pivots(leg), axis=0) for leg in range(4)])
        return knees, toes

    def _toe_pivots(self, leg: int) -> tuple[FloatArray, FloatArray]:
        """Where the two lower links of a leg put its toe constraint's pivots (world frame, m)."""
        c, ends = self._client, []
        for link, pivot in (
            (self._knee_ids[2 * leg + 1], TOE_PIVOT_RIGHT),
            (self._knee_ids[2 * leg], TOE_PIVOT_LEFT),
        ):
            ls = pb.getLinkState(self.robot, link, computeForwardKinematics=1, physicsClientId=c)
            p, _ = pb.multiplyTransforms(ls[0], ls[1], pivot, (0, 0, 0, 1), physicsClientId=c)
            ends.append(np.array(p))
        return ends[0], ends[1]

    def toe_gap_m(self) -> float:
        """Largest distance between the two pivots of a toe constraint (closed-chain check)."""
        return max(float(np.linalg.norm(np.subtract(*self._toe_pivots(leg)))) for leg in range(4))

    def total_mass_kg(self) -> float:
        """The robot's mass, base and every link (after any mass randomisation)."""
        c = self._client
        links = range(-1, pb.getNumJoints(self.robot, physicsClientId=c))
        return float(sum(pb.getDynamicsInfo(self.robot, link, physicsClientId=c)[0] for link in links))

    def close(self) -> None:
        if self._client >= 0:
            try:
                pb.disconnect(physicsClientId=self._client)
            except pb.error:
                pass
            self._client = -1

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
