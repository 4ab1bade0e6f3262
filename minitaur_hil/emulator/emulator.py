"""``Emulator``: the pybullet Minitaur behind the robot's own protocols.

Eight emulated MIT motor controllers and the CAN IMU (the drivers' device models) are served by one
``DeviceHost`` on the configured CAN transport; the base pose streams over NatNet the way Motive sends it.
The rest of the system cannot tell it from the robot except by the clock: IMU sample times and NatNet
timestamps are sim time (see ``config.py`` for the two clock modes).

Usage::

    with Emulator(EmulatorConfig(can=f"virtual:{uuid4()}", clock="lockstep")) as emu:
        bus = open_bus(emu.can_spec)           # and MocapSource: open_source(emu.natnet_url)
        ...                                    # MotorBus.cycle() drives physics, one period per full set
        emu.push(220.0, 0.5, "left")           # scenarios and faults never touch the robot's bus
        emu.set_fault("drop_replies", 3, motor="FL-L")
        emu.reset()

A physics state that goes NaN or infinite (a solver blow-up; never a request, which is refused first) stops the
emulated robot as a power failure would: motors, IMU and NatNet fall silent, ``status()["physics_error"]``
says why, the log says it once, and ``reset()`` brings it back as a power cycle does (motors in rest mode).
No thread dies of it.

Frames of the motor side: physics works in the direction-corrected joint frame; each emulated controller
sees ``motor = direction · joint + offset`` of its ``MotorConfig`` (the drivers' convention), so the bus
with the same configs reads back the physics' joint angles.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from typing import Any, Self

import numpy as np

from minitaur_hil.can.devices import DeviceHost, EmulatedImu, EmulatedMotor, FrameEvent
from minitaur_hil.can.socketcand import SocketcandServer
from minitaur_hil.can.spec import open_bus, parse_bus_spec
from minitaur_hil.emulator.config import EmulatorConfig, socketcand_address
from minitaur_hil.emulator.faults import EmulatorFaults
from minitaur_hil.emulator.lockstep import SteppingBus
from minitaur_hil.emulator.randomization import sample_variation
from minitaur_hil.emulator.scenarios import Direction, push_vector
from minitaur_hil.emulator.terrain import TerrainSpec
from minitaur_hil.emulator.world import MinitaurWorld, PhysicsBlowUpError, WorldConfig
from minitaur_hil.mocap.natnet_server import NatNetServer, RigidBodyPose

log = logging.getLogger(__name__)

_MAX_REALTIME_LAG_STEPS = 50  # further behind than this, the realtime clock drops time instead of bursting


class Emulator:
    """One emulated Minitaur: physics, CAN devices, NatNet server, optional control channel."""

    def __init__(self, config: EmulatorConfig | None = None) -> None:
        self.config = cfg = config or EmulatorConfig()
        # Validate the specs before anything is built, so that a bad one leaks no pybullet client.
        self._terrain = TerrainSpec.parse(cfg.terrain)
        self._serve_socketcand = socketcand_address(cfg.can)
        if self._serve_socketcand is None:
            parse_bus_spec(cfg.can)  # the drivers' message names the accepted forms
        self._rng = np.random.default_rng(cfg.seed)
        self._lock = threading.RLock()
        self._dir = np.array([float(m.direction) for m in cfg.motors])
        self._off = np.array([m.offset for m in cfg.motors])
        self._time_base = 0.0
        self.control_steps = 0
        self.realtime_overruns = 0
        self.world = MinitaurWorld(
            WorldConfig(
                sim_dt_s=cfg.sim_dt_s,
                solver_iterations=cfg.solver_iterations,
                self_collision=cfg.self_collision,
                terrain=self._terrain,
                settle_angles=tuple(cfg.settle_angles),
                settle_s=cfg.settle_s,
                overheat_protection=cfg.overheat_protection,
                gui=cfg.gui,
                held_until_enabled=cfg.held_until_enabled,
            )
        )
        lockstep = cfg.clock == "lockstep"
        # Lockstep: the firmware watchdog counts sim time; the STM32 flash-write silence after set-zero
        # would never end while sim time stands still between control steps, so it is not emulated there.
        clock = self._sim_clock if lockstep else time.monotonic
        self.motors = [
            EmulatedMotor(
                m,
                firmware=cfg.firmware,
                timeout_s=cfg.watchdog_s,
                clock=clock,
                zero_silence_s=0.0 if lockstep else 1.0,
                seed=cfg.seed * 100 + i,
            )
            for i, m in enumerate(cfg.motors)
        ]
        self.imu = EmulatedImu(cfg.imu)
        self.natnet: NatNetServer | None = None
        if cfg.natnet:
            self.natnet = NatNetServer(
                cfg.natnet_host,
                command_port=cfg.natnet_port,
                profile=cfg.natnet_profile,
                rate_hz=cfg.natnet_rate_hz,
                seed=cfg.seed,
            )
        self.faults = EmulatorFaults(self.motors, self.imu, self.natnet, cfg.natnet_body_id)
        self._socketcand: SocketcandServer | None = None
        self._host: DeviceHost | None = None
        self._stepping_bus: SteppingBus | None = None
        self._bus: Any = None
        self._control: Any = None
        self._physics_thread: threading.Thread | None = None
        self._step_pending = False
        self._stop = threading.Event()
        self._started = False
        self._closed = False
        self._frame_period = 1.0 / cfg.natnet_rate_hz
        self._next_frame_t = 0.0
        self._imu_period = 1.0 / cfg.imu_rate_hz
        self._next_imu_t = 0.0
        self._physics_error: str | None = None
        self._reset_world()

    # ------------------------------------------------------------------------------------------ lifecycle

    def start(self) -> Self:
        """Open the bus, start the NatNet server, the CAN host and (realtime) the physics thread."""
        if self._started:
            return self
        self._started = True
        cfg = self.config
        if self._serve_socketcand is not None:
            host, port = self._serve_socketcand
            internal = f"virtual:emulator-{uuid.uuid4().hex}"
            self._bus = open_bus(internal)
            self._socketcand = SocketcandServer(internal, host=host, port=port).start()
        else:
            self._bus = open_bus(cfg.can)
        if self.natnet is not None:
            self.natnet.start()
        if cfg.clock == "lockstep":
            self._stepping_bus = SteppingBus(self._bus, self._run_pending)
            self._host = DeviceHost(self._stepping_bus, self.motors, self.imu)
            self._host.on_after_frame(self._after_frame)
        else:
            self._host = DeviceHost(self._bus, self.motors, self.imu)
        self._publish(send_imu=False)
        self._send_pose()
        if cfg.control_port is not None:
            from minitaur_hil.emulator.control_channel import ControlServer

            self._control = ControlServer(self, cfg.control_host, cfg.control_port).start()
        if cfg.serve_in_thread:
            self._host.start()
        if cfg.clock == "realtime":
            self._physics_thread = threading.Thread(
                target=self._realtime_loop, name="emulator-physics", daemon=True
            )
            self._physics_thread.start()
        return self

    def close(self) -> None:
        """Stop every thread and close every socket and bus. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._physics_thread is not None:
            self._physics_thread.join(timeout=2.0)
        if self._control is not None:
            self._control.close()
        if self._host is not None:
            self._host.close()
        if self._stepping_bus is not None:
            self._stepping_bus.shutdown()
        if self._socketcand is not None:
            self._socketcand.close()
        if self._bus is not None:
            self._bus.shutdown()
        if self.natnet is not None:
            self.natnet.close()
        with self._lock:
            self.world.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def poll(self, timeout: float = 0.0) -> int:
        """Serve the frames waiting on the bus from the caller's thread (``serve_in_thread=False``).

        A pending lockstep period runs first, as before any frame; call it once per set of commands, e.g.
        ``MotorBus(..., after_send=emu.poll)``. Returns the number of frames handled.
        """
        if self._host is None:
            raise RuntimeError("Emulator.poll before start()")
        self.flush()
        return self._host.poll(timeout)

    def flush(self) -> bool:
        """Lockstep: run the period a completed set of commands left pending, now (from any thread).

        Returns whether one ran. Useful before reading the final state of an episode; the next frame on the
        bus would run it anyway.
        """
        with self._lock:
            if not self._step_pending:
                return False
            self._step_period()
            return True

    @property
    def step_pending(self) -> bool:
        """Single-thread lockstep: a full set arrived and its period runs at the next :meth:`poll`."""
        return self._step_pending

    # ------------------------------------------------------------------------------------------ addresses

    @property
    def can_spec(self) -> str:
        """The bus spec a client passes to ``open_bus`` (the socketcand port is known after ``start``)."""
        if self._socketcand is not None:
            return self._socketcand.spec
        return self.config.can

    @property
    def natnet_url(self) -> str | None:
        """``natnet://127.0.0.1:PORT`` after ``start`` (None without NatNet)."""
        if self.natnet is None or not self._started:
            return None
        return self.natnet.url

    @property
    def control_address(self) -> tuple[str, int] | None:
        """(host, port) of the emulator-only control channel, when enabled."""
        return None if self._control is None else self._control.address

    @property
    def physics_error(self) -> str | None:
        """Why the emulated robot stopped (its physics state went non-finite), or None while it runs."""
        return self._physics_error

    @property
    def sim_time(self) -> float:
        """Seconds of simulated time since the emulator was built (continues across resets)."""
        return self._time_base + self.world.sim_time

    def _sim_clock(self) -> float:
        return self._time_base + self.world.sim_time

    # ------------------------------------------------------------------------------------------ scenarios

    def reseed(self, seed: int) -> None:
        """Draw the start jitter and dynamics variation of the resets from here on from ``seed`` (a Gymnasium
        ``reset(seed=...)``); the terrain stays that of the emulator's own seed."""
        with self._lock:
            self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        """Put the robot back in the start pose (the operator's job on the real robot), re-randomised."""
        with self._lock:
            self._step_pending = False  # a period commanded for the old episode is not run in the new one
            try:
                self._reset_world()
            except PhysicsBlowUpError as exc:
                self._stopped_by(exc)
                raise
            if self._physics_error is not None:
                log.warning("emulator: reset after the physics stopped: back on, the motors in rest mode")
                self._physics_error = None
                for m in self.motors:
                    m.power_on()
            if self._started:
                self._publish(send_imu=True)
                self._send_pose()

    def _reset_world(self) -> None:
        self._time_base += self.world.sim_time
        variation = sample_variation(self.config.randomization, self._rng)
        jitter = self.config.start_jitter_rad
        angles = None
        if jitter > 0.0:
            angles = tuple(
                float(a)
                for a in np.asarray(self.config.settle_angles) + self._rng.uniform(-jitter, jitter, 8)
            )
        # The terrain layout depends on the seed only, not on how many resets came before.
        self.world.reset(variation, np.random.default_rng(self.config.seed), settle_angles=angles)
        self._next_frame_t = self.sim_time
        self._next_imu_t = self.sim_time

    def push(
        self, force_n: float, duration_s: float, direction: Direction | tuple[float, float, float] = "left"
    ) -> None:
        """Push the base with ``force_n`` newtons for ``duration_s`` sim seconds.

        ``direction`` is relative to the robot's heading ("left" = lateral, the paper's test) or a world
        vector (normalised here).
        """
        if not 0.0 <= force_n <= 5000.0 or not 0.0 < duration_s <= 60.0:
            raise ValueError("push: force must be within 0..5000 N and duration within (0, 60] s")
        with self._lock:
            vec = push_vector(direction, self.world.base_pose()[1])
            self.world.push((vec[0] * force_n, vec[1] * force_n, vec[2] * force_n), duration_s)

    def set_fault(self, knob: str, value: Any, motor: int | str | None = None) -> None:
        """Set one fault knob (``faults.py`` lists them)."""
        self.faults.set(knob, value, motor)

    def clear_faults(self) -> None:
        self.faults.clear()

    def status(self) -> dict[str, Any]:
        """A JSON-friendly summary: time, pose, counters, faults."""
        with self._lock:
            error = self._physics_error
            if error is None:
                pos, quat = self.world.base_pose()
                roll, pitch, _, _ = self.world.imu()
                q = self.world.q.tolist()
        stopped = error is not None  # no pose to give: it is not a number
        return {
            "sim_time": self.sim_time,
            "clock": self.config.clock,
            "physics_error": error,
            "control_steps": self.control_steps,
            "realtime_overruns": self.realtime_overruns,
            "held": self.world.held,
            "motors_enabled": [m.enabled for m in self.motors],
            "base_pos": None if stopped else list(pos),
            "base_quat": None if stopped else list(quat),
            "roll": None if stopped else roll,
            "pitch": None if stopped else pitch,
            "motor_q": None if stopped else q,
            "can": self.can_spec,
            "natnet": self.natnet_url,
            "terrain": str(self._terrain),
            "faults": self.faults.snapshot(),
        }

    # ------------------------------------------------------------------------------------------ stepping

    def _after_frame(self, event: FrameEvent) -> None:
        """Lockstep: the reply to the command completing a set has been sent; its period is now pending and
        runs before the host handles the next frame (``lockstep.py`` explains why not right here)."""
        if not event.full_set:
            return
        if self._step_pending:  # a second set before any other frame: cannot happen with one bus reader
            self._step_period()
        self._step_pending = True

    def _run_pending(self) -> None:
        if self._step_pending:  # cheap check on every frame; re-checked under the lock
            self.flush()

    def _step_period(self) -> None:
        with self._lock:
            self._step_pending = False
            try:
                self._advance(self.config.steps_per_period)
                self.control_steps += 1
                self._publish(send_imu=True)
            except Exception as exc:  # noqa: BLE001 - the CAN host thread runs this: it must not die of it
                self._stopped_by(exc)

    def _stopped_by(self, exc: BaseException) -> None:
        """The physics failed: the robot goes dark (silent motors, no IMU, no pose) until :meth:`reset`."""
        if self._physics_error is not None:
            return
        if isinstance(exc, PhysicsBlowUpError):
            self._physics_error = str(exc)
            log.error("emulator: the physics stopped: %s", exc)
        else:
            self._physics_error = f"physics step failed: {type(exc).__name__}: {exc}"
            log.error("emulator: the physics stopped: its step failed", exc_info=exc)
        log.error("emulator: motors, IMU and NatNet are silent until a reset (the emulator's power cycle)")
        for m in self.motors:
            m.power_off()

    def _advance(self, n: int) -> None:
        """Step physics ``n`` sim steps, re-reading the firmware commands at least every NatNet frame."""
        if self._physics_error is not None:
            return
        world, dt = self.world, self.config.sim_dt_s
        # The firmware watchdog can only change a command mid-period when a period outlasts it; otherwise
        # one read per period is exact (and saves eight property calls per NatNet chunk).
        reread = self.config.watchdog_s > 0.0 and n * dt > self.config.watchdog_s
        self._apply_commands()
        first = True
        while n > 0:
            if reread and not first:
                self._apply_commands()
            first = False
            until_frame = max(1, math.ceil((self._next_frame_t - self.sim_time) / dt - 1e-9))
            k = min(n, until_frame)
            world.step(k)
            world.check_finite()  # before the pose goes out on NatNet
            n -= k
            if self.sim_time >= self._next_frame_t - 1e-9:
                self._send_pose()
                self._next_frame_t += self._frame_period

    def _apply_commands(self) -> None:
        w, d, off = self.world, self._dir, self._off
        for i, m in enumerate(self.motors):
            c = m.command
            w.q_des[i] = (c.q_des - off[i]) * d[i]
            w.qd_des[i] = c.qd_des * d[i]
            w.kp[i] = c.kp
            w.kd[i] = c.kd
            w.tau_ff[i] = c.tau_ff * d[i]
            w.enabled[i] = 1.0 if c.enabled else 0.0

    def _publish(self, send_imu: bool) -> None:
        """Hand the sensed state to the device models (motor side) and, optionally, send an IMU sample."""
        if self._physics_error is not None:
            return
        w, d, off = self.world, self._dir, self._off
        q, qd = w.observed_motors()
        q_m = (d * q + off).tolist()
        qd_m = (d * qd).tolist()
        tau_m = (d * w.tau_observed).tolist()
        temp = w.temperature_c.tolist()
        for i, m in enumerate(self.motors):
            m.set_measured(q_m[i], qd_m[i], tau_m[i], temp[i])
        roll, pitch, roll_rate, pitch_rate = w.observed_imu()
        self.imu.set_measured(roll, pitch, roll_rate, pitch_rate, self.sim_time)
        if send_imu and self._host is not None:
            self._host.send_imu()

    def _send_pose(self) -> None:
        if self.natnet is None or self.faults.mocap_loss or not self._started or self._physics_error:
            return
        pos, quat = self.world.base_pose()
        if self.config.gui:
            self.world.follow_camera()
        body = RigidBodyPose(self.config.natnet_body_id, self.config.natnet_body_name, pos, quat)
        try:
            self.natnet.send_frame([body], timestamp=self.sim_time)
        except OSError as exc:  # a vanished client must not stop physics
            log.warning("emulator: NatNet send failed: %s", exc)

    def _realtime_loop(self) -> None:
        """Pace physics to the wall clock; IMU frames at ``imu_rate_hz``, NatNet at its rate."""
        dt = self.config.sim_dt_s
        t0 = time.perf_counter()
        done = 0
        while not self._stop.is_set():
            due = int((time.perf_counter() - t0) / dt) - done
            if due <= 0:
                time.sleep(max(0.0, (done + 1) * dt - (time.perf_counter() - t0)))
                continue
            if due > _MAX_REALTIME_LAG_STEPS:  # the CPU could not keep up: drop the time, do not burst
                self.realtime_overruns += 1
                t0 += (due - 1) * dt
                due = 1
            with self._lock:
                try:
                    self._advance(due)
                    send_imu = self.sim_time >= self._next_imu_t - 1e-9
                    if send_imu:
                        self._next_imu_t += self._imu_period
                        if self._next_imu_t < self.sim_time:
                            self._next_imu_t = self.sim_time + self._imu_period
                    self._publish(send_imu=send_imu)
                except Exception as exc:  # noqa: BLE001 - the physics thread lives on, to step after a reset
                    self._stopped_by(exc)
            done += due
