"""``EmulatorConfig``: everything that defines one emulated robot and how it is served.

Transports (``can``):

* ``virtual:NAME`` — python-can's in-process bus (tests, the built-in emulator of ``train``); clients in the
  same process open the same spec.
* ``socketcan:vcan0`` — a kernel CAN interface, for the emulator as a separate process on Linux with vcan.
* ``socketcand:127.0.0.1:PORT`` — the emulator serves an internal virtual bus over the socketcand protocol
  on that address (PORT 0 = pick a free one; read ``Emulator.can_spec`` for the one to connect to). The
  cross-process transport for kernels without CAN support.

Clocks (``clock``):

* ``lockstep`` — a set of 8 ordinary commands (every motor commanded since the last step) makes one
  ``control_period_s`` of physics pending; it runs after the reply to the 8th command and before the host
  handles any later frame (``lockstep.py``), so nothing moves between sets and the control side may take as
  long as it likes. Fastest in process: ``serve_in_thread=False`` and ``MotorBus(after_send=emulator.poll)``
  (physics runs inside the poll, before the bus starts its reply deadline, so reply timeouts keep their
  hardware values). Served from the host thread (``serve_in_thread=True``, and every cross-process
  transport), the next cycle's replies wait for the pending physics: the control side's reply timeout must
  cover one period of physics (tens of milliseconds on a loaded CPU). ``Emulator.sim_time`` after a cycle is
  the time of the state its replies reported; ``Emulator.flush()`` runs a pending period at once.
* ``realtime`` — physics is paced to the wall clock at ``1 / sim_dt_s`` (1 kHz) in its own thread, whatever
  the bus does; the motor watchdogs run on the wall clock.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from minitaur_hil.can.config import ImuConfig, MotorConfig, default_motor_configs
from minitaur_hil.emulator.randomization import RandomizationRanges
from minitaur_hil.rl.config import SEED_MAX

ClockMode = Literal["lockstep", "realtime"]


class EmulatorConfig(BaseModel):
    """One emulated robot. Times in seconds, rates in Hz. A pydantic model like every configuration of the
    package: unknown fields and out-of-range values raise ``ValueError`` (pydantic's ``ValidationError``)."""

    model_config = ConfigDict(extra="forbid")

    #: Bus spec (see the module docstring).
    can: str = "virtual:minitaur-emulator"
    clock: ClockMode = "lockstep"
    #: Seeds the terrain layout, the randomiser and the fault-injection generators.
    seed: int = Field(default=0, ge=0, le=SEED_MAX)
    #: ``flat``, ``slope:DEG``, ``blocks:N``, ``steps:H`` (see ``terrain.py``).
    terrain: str = "flat"
    gui: bool = False
    #: Serve the base pose over NatNet (unicast to clients that connect, Y-up on the wire).
    natnet: bool = True
    natnet_host: str = "127.0.0.1"
    natnet_port: int = 0
    natnet_profile: Literal["4.1", "3.1"] = "4.1"
    natnet_rate_hz: float = 120.0
    natnet_body_id: int = 1
    natnet_body_name: str = "minitaur"
    #: Lockstep: sim time advanced per full set of motor commands (the bus cycle period).
    control_period_s: float = 0.02
    sim_dt_s: float = 0.001
    solver_iterations: int = 15
    self_collision: bool = True
    #: Realtime: IMU frames per second (lockstep sends one sample per control period).
    imu_rate_hz: float = 200.0
    #: Firmware profile of the emulated MIT controllers and their command watchdog (0 = off).
    firmware: Literal["stm32", "mbed"] = "stm32"
    watchdog_s: float = 0.025
    motors: list[MotorConfig] = Field(default_factory=default_motor_configs, min_length=8, max_length=8)
    imu: ImuConfig = Field(default_factory=ImuConfig)
    randomization: RandomizationRanges = Field(default_factory=RandomizationRanges)
    #: The settle pose (joint frame, rad) held after each reset, and for how long.
    settle_angles: tuple[float, ...] = Field(default=(math.pi / 2.0,) * 8, min_length=8, max_length=8)
    settle_s: float = 0.5
    #: Each reset settles at ``settle_angles`` plus a uniform draw of ±this per motor (rad) from the emulator's
    #: seeded generator: starts that differ, reproducibly (an evaluation's episodes are then samples, not one
    #: episode repeated). 0: every reset is the same.
    start_jitter_rad: float = Field(default=0.0, ge=0.0, le=0.3)
    #: After each reset, hold the robot still in its settled start pose until a motor is enabled, as an operator
    #: holds a robot that is switched off (a separate emulator: pre-flight and the stand-up ramp then start from
    #: the pose a person would set). Off in-process, where the enable follows the reset at once.
    held_until_enabled: bool = False
    overheat_protection: bool = False
    #: Serve CAN from a thread of the emulator's own (default). False: the caller pumps ``Emulator.poll``,
    #: e.g. ``MotorBus(..., after_send=emu.poll)`` for a single-thread lockstep (no thread hand-offs).
    serve_in_thread: bool = True
    #: Emulator-only control channel (JSON lines over TCP on loopback): None = off, 0 = a free port.
    control_port: int | None = None
    control_host: str = "127.0.0.1"

    @model_validator(mode="after")
    def _consistent(self) -> EmulatorConfig:
        if not 0.0001 <= self.sim_dt_s <= 0.01:
            raise ValueError(f"sim_dt_s must be within 0.0001..0.01 s, got {self.sim_dt_s}")
        steps = self.control_period_s / self.sim_dt_s
        if self.control_period_s <= 0 or abs(steps - round(steps)) > 1e-6:
            raise ValueError(
                f"control_period_s ({self.control_period_s}) must be a positive multiple of sim_dt_s "
                f"({self.sim_dt_s})"
            )
        if not 1.0 <= self.natnet_rate_hz <= 1000.0:
            raise ValueError(f"natnet_rate_hz must be within 1..1000, got {self.natnet_rate_hz}")
        if not 1 <= self.solver_iterations <= 1000:
            raise ValueError(f"solver_iterations must be within 1..1000, got {self.solver_iterations}")
        return self

    @property
    def steps_per_period(self) -> int:
        return round(self.control_period_s / self.sim_dt_s)


def socketcand_address(spec: str) -> tuple[str, int] | None:
    """(host, port) to serve for ``socketcand:HOST:PORT`` (PORT 0 = a free one); None for other kinds."""
    kind, _, rest = spec.strip().partition(":")
    if kind != "socketcand":
        return None
    usage = f"bad emulator CAN spec {spec!r}; expected socketcand:HOST:PORT (PORT 0 = a free one)"
    host, _, port_text = rest.partition(":")
    try:
        port = int(port_text.split(":", 1)[0])
    except ValueError:
        raise ValueError(usage) from None
    if not host or not 0 <= port < 65536:
        raise ValueError(usage)
    return host, port
