"""``MotorBus``: eight (or any number of) MIT-mode motors on one python-can bus.

One ``cycle(commands)`` per control step sends every command, then reads the bus until each motor has
replied or the deadline passes. The cycle runs in the caller's thread and is the bus's only reader: no
Notifier, no listener, so no exception can die inside a listener and no thread hop adds latency. Frames that
are not motor replies go to the attached ``Imu``; everything else is counted in ``stats``.

Usage::

    bus = open_bus("virtual:robot")
    with MotorBus(bus, default_motor_configs(), reply_timeout_s=0.005, imu=Imu()) as motors:
        motors.enable()                                  # limp command, fresh reply, then enter
        states = motors.cycle([MotorCommand(q=0.3, kp=5.0, kd=0.1)] * 8)
        states[0].q, states[0].fresh, motors.stats.missing
    # leaving the block disables the motors (damping, physical zero, exit)

Commands and states are joint side: the bus applies ``motor = direction * joint + offset`` and unwraps the
motor's 16-bit position by counting crossings. Missing, late, garbled or implausible replies are counted and
reported as stale state (``fresh = False``, growing ``age_s``); ``cycle()`` never raises. Lifecycle calls
(``enable``, ``zero``) raise ``MotorBusError`` when a motor does not confirm; ``disable`` never raises.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Self

import can

from minitaur_hil.can.config import MotorConfig, check_unique_ids
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.mit import ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO, MitCodec
from minitaur_hil.can.mit import REPLY_HEAD as _REPLY6
from minitaur_hil.can.motor_types import (
    _LIMP,
    FAULT_NAMES,
    MotorBusError,
    MotorBusStats,
    MotorCommand,
    MotorState,
)

__all__ = ["FAULT_NAMES", "MotorBus", "MotorBusError", "MotorBusStats", "MotorCommand", "MotorState"]

log = logging.getLogger(__name__)

_WARN_EVERY_S = 5.0


class _Throttle:
    """Log a repeating warning once per interval with a count, not once per frame (500 Hz floods)."""

    def __init__(self) -> None:
        self._last: dict[str, tuple[float, int]] = {}

    def warn(self, key: str, text: str, *args: object) -> None:
        now = time.monotonic()
        last, suppressed = self._last.get(key, (-math.inf, 0))
        if now - last >= _WARN_EVERY_S:
            log.warning(text + (f" (+{suppressed} more since last report)" if suppressed else ""), *args)
            self._last[key] = (now, 0)
        else:
            self._last[key] = (last, suppressed + 1)


class _Slot:
    """Per-motor bookkeeping: codec, unwrap state, latest accepted reply."""

    __slots__ = (
        "cfg",
        "codec",
        "fault",
        "p_motor",
        "qd_motor",
        "raw_last",
        "rejects",
        "t_rx",
        "tau_motor",
        "temperature",
        "turns",
        "v_limit",
    )

    def __init__(self, cfg: MotorConfig) -> None:
        self.cfg = cfg
        self.codec = MitCodec(cfg.ranges)
        self.raw_last: int | None = None
        self.turns = 0
        self.rejects = 0
        self.p_motor = self.qd_motor = self.tau_motor = 0.0
        self.temperature: float | None = None
        self.fault = 0
        self.t_rx = -math.inf
        self.v_limit = max(abs(cfg.ranges.v_min), abs(cfg.ranges.v_max))


class MotorBus:
    """MIT-mode motors on one python-can bus (see the module docstring)."""

    def __init__(
        self,
        bus: can.BusABC,
        motors: Sequence[MotorConfig],
        *,
        reply_timeout_s: float = 0.005,
        imu: Imu | None = None,
        clock: Callable[[], float] = time.monotonic,
        after_send: Callable[[], object] | None = None,
        owns_bus: bool = False,
        frame_tap: Callable[[can.Message, bool], object] | None = None,
    ) -> None:
        """
        :param reply_timeout_s: deadline for all replies, from the last command sent (s).
        :param imu: an ``Imu`` on the same bus; its frames are decoded while the cycle reads.
        :param after_send: called after the commands were sent and before replies are read, e.g. a
            ``DeviceHost.poll`` for single-thread lockstep emulation.
        :param owns_bus: shut the bus down in ``close()``.
        :param frame_tap: called with ``(frame, is_rx)`` for every frame sent and read, in this thread (e.g.
            ``lambda m, rx: recorder.log_can(...)``): a log of the bus without a second reader. It must not
            block; its exceptions are counted in ``stats.tap_errors`` and never propagate.
        """
        check_unique_ids(list(motors), imu.config if imu is not None else None)
        self.bus = bus
        self.configs = list(motors)
        self.names = [m.name for m in self.configs]
        self.reply_timeout_s = reply_timeout_s
        self.imu = imu
        self.clock = clock
        self.after_send = after_send
        self.owns_bus = owns_bus
        self.frame_tap = frame_tap
        self.stats = MotorBusStats(missing_by_motor=dict.fromkeys(self.names, 0))
        self._slots = [_Slot(m) for m in self.configs]
        self._by_id = {m.can_id: i for i, m in enumerate(self.configs)}
        self._reply_ids = frozenset(m.reply_id for m in self.configs)
        self._pending: set[int] = set()
        self._overdue: set[int] = set()
        self._fresh: set[int] = set()
        self._count_missing = True
        self.enabled = False
        self._closed = False
        self._warn = _Throttle()

    # -- the control path ---------------------------------------------------------------------------------

    def cycle(self, commands: Sequence[MotorCommand]) -> list[MotorState]:
        """Send one command per motor (config order), collect replies by motor ID; never raises."""
        n = len(self._slots)
        if len(commands) != n:
            self.stats.invalid_commands += abs(len(commands) - n)
            commands = [*commands[:n], *([_LIMP] * (n - len(commands)))]
        frames = [(i, self._encode(i, c)) for i, c in enumerate(commands)]
        self._transact(frames)
        self.stats.cycles += 1
        return self.states()

    def damp(self, kd: float) -> list[MotorState]:
        """One cycle of pure damping (kp = 0, τ = 0): the first half of a safe stop."""
        return self.cycle([MotorCommand.damping(kd)] * len(self._slots))

    def states(self) -> list[MotorState]:
        """Joint-side state of every motor, as of now (ages grow between cycles)."""
        now = self.clock()
        out = []
        for i, s in enumerate(self._slots):
            cfg = s.cfg
            d = cfg.direction
            out.append(
                MotorState(
                    cfg.name,
                    d * (s.p_motor - cfg.offset),
                    d * s.qd_motor,
                    d * s.tau_motor,
                    s.temperature,
                    s.fault,
                    now - s.t_rx,
                    i in self._fresh,
                    s.p_motor,
                    s.t_rx,
                )
            )
        return out

    def _encode(self, i: int, c: MotorCommand) -> bytes:
        cfg = self._slots[i].cfg
        q, qd, kp, kd, tau = c.q, c.qd, c.kp, c.kd, c.tau
        if not (
            math.isfinite(q)
            and math.isfinite(qd)
            and math.isfinite(kp)
            and math.isfinite(kd)
            and math.isfinite(tau)
        ):
            # A NaN must not reach the truncating cast; damp if the damping gain is usable, else go limp.
            self.stats.invalid_commands += 1
            q, qd, kp, tau = 0.0, 0.0, 0.0, 0.0
            kd = c.kd if math.isfinite(c.kd) else 0.0
        d = cfg.direction
        return self._slots[i].codec.pack_command(d * q + cfg.offset, d * qd, kp, kd, d * tau)

    def _transact(self, frames: Sequence[tuple[int, bytes]], timeout_s: float | None = None) -> set[int]:
        """Send ``frames`` (motor index, data) and read until each addressed motor replied or time is up."""
        self._drain()
        self._fresh.clear()
        bus, stats = self.bus, self.stats
        pending = self._pending
        pending.clear()
        t_first = self.clock()
        for i, data in frames:
            out = can.Message(arbitration_id=self._slots[i].cfg.can_id, data=data, is_extended_id=False)
            try:
                bus.send(out)
            except (can.CanError, OSError, ValueError) as exc:
                stats.send_errors += 1
                self._warn.warn("send", "motor bus: send to %s failed: %s", self.names[i], exc)
                continue
            stats.sent += 1
            pending.add(i)
            if self.frame_tap is not None:
                self._tap(out, False)
        if self.after_send is not None:
            try:
                self.after_send()
            except Exception as exc:  # noqa: BLE001 -- an emulator bug must not raise out of the control path
                stats.after_send_errors += 1
                self._warn.warn("after-send", "motor bus: after_send hook failed: %r", exc)
        deadline = self.clock() + (self.reply_timeout_s if timeout_s is None else timeout_s)
        recv = bus.recv
        while pending:
            # Past the deadline, still take what is already queued: a reply that arrived in time must not
            # count as missing because this thread was descheduled.
            remaining = max(0.0, deadline - self.clock())
            try:
                msg = recv(timeout=remaining)
            except (can.CanError, OSError, ValueError) as exc:
                stats.recv_errors += 1
                self._warn.warn("recv", "motor bus: receive failed: %s", exc)
                break
            if msg is None:
                break
            self._dispatch(msg, self.clock())
        stats.last_round_trip_s = self.clock() - t_first
        if pending and self._count_missing:
            stats.missing += len(pending)
            for i in pending:
                stats.missing_by_motor[self.names[i]] += 1
        self._overdue |= pending
        replied = set(self._fresh)
        pending.clear()
        return replied

    def _drain(self) -> None:
        """Read what arrived between cycles: IMU frames, late replies (counted, kept as stale state)."""
        for _ in range(10_000):
            try:
                msg = self.bus.recv(timeout=0.0)
            except (can.CanError, OSError, ValueError) as exc:
                self.stats.recv_errors += 1
                self._warn.warn("recv", "motor bus: receive failed: %s", exc)
                return
            if msg is None:
                return
            self._dispatch(msg, self.clock())

    def _tap(self, msg: can.Message, is_rx: bool) -> None:
        try:
            self.frame_tap(msg, is_rx)  # type: ignore[misc]  # set: checked by the caller
        except Exception as exc:  # noqa: BLE001 -- a logging problem must never stop the control path
            self.stats.tap_errors += 1
            self._warn.warn("tap", "motor bus: frame tap failed: %r", exc)

    def _dispatch(self, msg: can.Message, now: float) -> None:
        stats = self.stats
        if self.frame_tap is not None:
            self._tap(msg, True)
        if msg.is_error_frame:
            stats.error_frames += 1
            self._warn.warn("error-frame", "motor bus: error frame on the bus (id %#x)", msg.arbitration_id)
            return
        aid = msg.arbitration_id
        if not msg.is_extended_id and not msg.is_remote_frame and aid in self._reply_ids:
            self._reply(aid, msg.data, now)
        elif self.imu is not None and self.imu.handle(msg, now):
            stats.imu_frames += 1
        else:
            stats.unknown_id += 1

    def _reply(self, aid: int, data: bytes | bytearray, now: float) -> None:
        stats = self.stats
        i = self._by_id.get(data[0]) if len(data) > 0 else None
        if i is None or self._slots[i].cfg.reply_id != aid:
            stats.wrong_motor_id += 1
            self._warn.warn(
                "motor-id",
                "motor bus: reply on %#x names no configured motor (byte 0 = %s)",
                aid,
                data[0] if len(data) else None,
            )
            return
        s = self._slots[i]
        if len(data) != s.cfg.reply_len:
            stats.bad_dlc += 1
            self._warn.warn(
                "dlc",
                "motor bus: %s replied with %d bytes, expected %d",
                s.cfg.name,
                len(data),
                s.cfg.reply_len,
            )
            return
        if i in self._pending:
            late = False
        elif i in self._overdue:
            late = True
        else:
            stats.duplicate += 1  # no command outstanding: a replayed, foreign or doubled frame
            return
        _, p_raw, b3, b4, b5 = _REPLY6.unpack_from(data)
        turns = s.turns
        if s.raw_last is not None:
            step = p_raw - s.raw_last
            if step > 0x8000:
                turns -= 1
            elif step < -0x8000:
                turns += 1
        p = s.codec.position(p_raw + turns * 0x10000)
        if s.raw_last is not None and not self._plausible(s, p, now) and s.rejects < 1:
            # One outlier is rejected; a second reply in a row far from the held value means the held value
            # was the outlier (or the motor really moved during a gap): take it.
            s.rejects += 1
            stats.implausible += 1
            self._warn.warn(
                "jump",
                "motor bus: %s reply rejected: position %.3f rad is out of reach of %.3f",
                s.cfg.name,
                p,
                s.p_motor,
            )
            return
        s.raw_last, s.turns, s.rejects = p_raw, turns, 0
        s.p_motor = p
        s.qd_motor = s.codec.velocity((b3 << 4) | (b4 >> 4))
        s.tau_motor = s.codec.torque(((b4 & 0xF) << 8) | b5)
        if len(data) == 8:
            s.temperature = s.cfg.temperature_c(data[6])
            s.fault = data[7]
        s.t_rx = now
        stats.replies += 1
        if late:
            stats.late += 1
            self._overdue.discard(i)
        else:
            self._pending.discard(i)
            self._fresh.add(i)

    @staticmethod
    def _plausible(s: _Slot, p: float, now: float) -> bool:
        """Reject a position no motor could have reached since the last reply (a garbled frame)."""
        return abs(p - s.p_motor) <= 2.0 * s.v_limit * (now - s.t_rx) + 0.2

    # -- lifecycle ----------------------------------------------------------------------------------------

    def _limp_frames(self, indices: Sequence[int], at_measured: bool) -> list[tuple[int, bytes]]:
        out = []
        for i in indices:
            s = self._slots[i]
            p = s.p_motor if at_measured else 0.0
            out.append((i, s.codec.pack_command(p, 0.0, 0.0, 0.0, 0.0)))
        return out

    def _indices(self, names: Sequence[str] | None) -> list[int]:
        if names is None:
            return list(range(len(self._slots)))
        unknown = [n for n in names if n not in self.names]
        if unknown:
            raise ValueError(f"unknown motor(s) {unknown}; configured: {self.names}")
        return [self.names.index(n) for n in names]

    def enable(self, timeout_s: float = 0.05) -> None:
        """Enter motor mode safely: limp command first (so a stale stored command cannot kick), a fresh
        reply from every motor, a limp command at the measured position, then ``FF..FC``, confirmed.

        The motors are then limp; hold them by commanding ``states()[i].q`` before raising kp.

        :raises MotorBusError: a motor did not reply (nothing was enabled) or did not confirm motor mode
            (every motor was sent back to rest).
        """
        idx = self._indices(None)
        replied = self._transact(self._limp_frames(idx, at_measured=False), timeout_s)
        silent = [self.names[i] for i in idx if i not in replied]
        if silent:
            raise MotorBusError(f"no reply from {silent}: check power, CAN IDs, bit rate, MIT mode")
        self._transact(self._limp_frames(idx, at_measured=True), timeout_s)
        replied = self._transact([(i, ENTER_MOTOR_MODE) for i in idx], timeout_s)
        failed = [self.names[i] for i in idx if i not in replied]
        if failed:
            self._transact([(i, EXIT_MOTOR_MODE) for i in idx], timeout_s)
            raise MotorBusError(f"{failed} did not confirm motor mode; all motors sent back to rest")
        self.enabled = True

    def disable(self, kd: float = 0.5, damp_s: float = 0.0, timeout_s: float = 0.05) -> list[str]:
        """Damping (kp = 0, kd) for ``damp_s``, a physical-zero command, then exit motor mode.

        Never raises; returns the names of motors that did not confirm the exit.
        """
        idx = self._indices(None)
        t_end = self.clock() + damp_s
        while True:
            self.damp(kd)
            if self.clock() >= t_end:
                break
            time.sleep(0.005)
        self._transact(self._limp_frames(idx, at_measured=False), timeout_s)
        unconfirmed = set(idx)
        for _ in range(3):
            unconfirmed -= self._transact([(i, EXIT_MOTOR_MODE) for i in sorted(unconfirmed)], timeout_s)
            if not unconfirmed:
                break
        self.enabled = False
        names = [self.names[i] for i in sorted(unconfirmed)]
        if names:
            log.warning("motor bus: %s did not confirm exit from motor mode", names)
        return names

    def zero(
        self,
        names: Sequence[str] | None = None,
        *,
        timeout_s: float = 3.0,
        tolerance_rad: float = 0.02,
        poll_s: float = 0.02,
    ) -> dict[str, float]:
        """Set the motors' current position as zero. Only while disabled; waits out the motors' silence
        (STM32 firmware writes flash for about a second) and verifies ``|position| <= tolerance_rad``.

        :returns: the motor-side position each motor reported after zeroing (rad).
        :raises MotorBusError: when enabled, or when a motor does not verify within ``timeout_s``.
        """
        if self.enabled:
            raise MotorBusError("refusing to zero while motors are enabled: disable first")
        idx = self._indices(names)
        self._count_missing = False  # the post-zero silence is expected, not a fault
        try:
            self._transact([(i, SET_ZERO) for i in idx], poll_s)
            for i in idx:
                s = self._slots[i]
                s.raw_last, s.turns, s.t_rx = None, 0, -math.inf  # a new frame: restart unwrapping
            verified: dict[int, float] = {}
            deadline = self.clock() + timeout_s
            every = self._indices(None)
            while len(verified) < len(idx) and self.clock() < deadline:
                # Poll every motor (limp, they are all disabled): a lockstep emulator advances its clock
                # only on a full command set, and the silence is measured on that clock.
                replied = self._transact(self._limp_frames(every, at_measured=False), poll_s)
                for i in (i for i in idx if i in replied and i not in verified):
                    if abs(self._slots[i].p_motor) <= tolerance_rad:
                        verified[i] = self._slots[i].p_motor
                    else:
                        self._slots[i].raw_last = None  # still the old frame: keep polling
                if len(verified) < len(idx):
                    time.sleep(poll_s)
        finally:
            self._count_missing = True
        failed = [self.names[i] for i in idx if i not in verified]
        if failed:
            raise MotorBusError(f"{failed} did not report |position| <= {tolerance_rad} rad after zeroing")
        return {self.names[i]: p for i, p in verified.items()}

    def close(self) -> None:
        """Disable if enabled (best effort), then shut the bus down if owned. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.enabled:
                self.disable()
        finally:
            if self.owns_bus:
                self.bus.shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
