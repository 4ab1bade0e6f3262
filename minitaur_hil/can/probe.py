"""Bus-level procedures a command runs on the motors: probing CAN IDs, and holding the pose for a while.

``scan_ids`` sends one zero-gain (limp) MIT command per CAN ID and collects who answers; ``hold_pose`` enables
the motors, holds the pose they are in, stops at the first fault, and always disables them again. Both are what
``minitaur-hil motors scan`` and ``motors enable`` run; they work on any python-can bus / ``MotorBackend``.

Usage::

    found = scan_ids(bus, range(1, 33), ranges={m.can_id: m.ranges for m in configs}, reply_timeout_s=0.02)
    result = hold_pose(motor_bus, kp=2.0, kd=0.1, duration_s=3.0, rate_hz=200.0)
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import can

from minitaur_hil.can.backend import MotorBackend
from minitaur_hil.can.config import MitRanges
from minitaur_hil.can.mit import MitCodec
from minitaur_hil.can.motor_types import MotorCommand, MotorState

__all__ = ["HoldResult", "ScanReply", "hold_pose", "scan_ids"]


@dataclass(frozen=True)
class ScanReply:
    """One motor that answered the probe."""

    can_id: int
    reply_id: int
    dlc: int
    #: The reported position, motor side as the motor reports it (rad; no direction or offset applied).
    position: float


def scan_ids(
    bus: can.BusABC,
    ids: Iterable[int],
    *,
    ranges: Mapping[int, MitRanges] | None = None,
    reply_timeout_s: float = 0.02,
) -> dict[int, ScanReply]:
    """Probe each CAN ID with a zero-gain (limp) command and wait up to ``reply_timeout_s`` for its reply.

    An enabled motor that receives the probe goes limp. A reply counts when it is 6 to 8 bytes long and its
    first byte names the probed ID; ``ranges`` (by CAN ID; default ``MitRanges()``) decode its position.
    """
    found: dict[int, ScanReply] = {}
    for can_id in ids:
        codec = MitCodec((ranges or {}).get(can_id, MitRanges()))
        bus.send(
            can.Message(arbitration_id=can_id, data=codec.pack_command(0, 0, 0, 0, 0), is_extended_id=False)
        )
        deadline = time.monotonic() + reply_timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            msg = bus.recv(timeout=remaining)
            if msg is None:
                break
            data = bytes(msg.data)
            if len(data) in (6, 7, 8) and data[0] == can_id and not msg.is_error_frame:
                position = codec.position(codec.unpack_reply(data).p_raw)
                found[can_id] = ScanReply(can_id, msg.arbitration_id, len(data), position)
                break
    return found


@dataclass(frozen=True)
class HoldResult:
    """How a ``hold_pose`` ended."""

    #: The states of the last cycle while enabled.
    states: list[MotorState]
    #: ``"NAME: fault"`` for each motor that reported a fault while enabled (the hold stopped there).
    faults: list[str]
    #: Motors that did not confirm leaving motor mode.
    unconfirmed: list[str]
    #: Ctrl-C ended the hold early (the motors were still disabled).
    interrupted: bool


def hold_pose(
    motors: MotorBackend,
    *,
    kp: float,
    kd: float,
    duration_s: float,
    rate_hz: float,
    on_cycle: Callable[[list[MotorState]], None] | None = None,
    disable_kd: float = 0.2,
    disable_damp_s: float = 0.2,
) -> HoldResult:
    """Enable the motors, hold the pose they are in at ``kp``/``kd`` for ``duration_s`` at ``rate_hz``, stop at
    the first motor fault or Ctrl-C, then disable (damping at ``max(kd, disable_kd)`` for ``disable_damp_s``)
    whatever happened. ``on_cycle`` sees every cycle's states (a live view).

    :raises minitaur_hil.can.motor_bus.MotorBusError: a motor did not confirm the enable (nothing stays enabled).
    """
    motors.enable()
    states: list[MotorState] = []
    faults: list[str] = []
    interrupted = False
    try:
        commands = [MotorCommand.hold(s.q, kp, kd) for s in motors.states()]
        t_end = time.monotonic() + duration_s
        while True:
            states = motors.cycle(commands)
            faults = [f"{s.name}: {s.fault_name}" for s in states if s.fault]
            if on_cycle is not None:
                on_cycle(states)
            if faults or time.monotonic() >= t_end:
                break
            time.sleep(1.0 / rate_hz)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        unconfirmed = motors.disable(kd=max(kd, disable_kd), damp_s=disable_damp_s)
    return HoldResult(states, faults, unconfirmed, interrupted)
