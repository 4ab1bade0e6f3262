"""The firmware side of both CAN protocols: an emulated MIT motor controller, an emulated CAN IMU, and a
``DeviceHost`` that serves them on one python-can bus from one thread.

Used by the tests, the CLI's no-robot mode (``demo``) and the pybullet emulator. Physics talks to the
devices through two hooks per motor: ``set_measured(q, qd, tau, temperature)`` (what the encoder and current
sensor read, motor side, physics frame) and ``command`` / ``torque(q, qd, dt)`` (what the firmware would
drive).

Lockstep usage (physics advances once per full set of 8 commands)::

    host = DeviceHost(bus, [EmulatedMotor(cfg, clock=sim.time) for cfg in configs], EmulatedImu())
    def step(event: FrameEvent) -> None:
        if event.full_set:                 # the 8th command's reply has just been sent
            sim.step([m.torque(q, qd, dt) for m, (q, qd) in ...]);  for m: m.set_measured(...)
            host.imu.set_measured(...); host.send_imu()
    host.on_after_frame(step)
    host.start()        # or call host.poll() from the control thread for a single-thread lockstep

Firmware behaviour reproduced (``docs/reference/mit_motor_can.md`` §4–§11): replies packed before the command is applied,
truncating conversions with wrap, enter/exit/zero per firmware profile, the stored command surviving into
motor mode (STM32: the "initial kick"), the 25 ms command watchdog going limp while staying enabled,
error and temperature bytes in 8-byte replies.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import random
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple, Self

import can

from minitaur_hil.can.budget import frame_bits
from minitaur_hil.can.config import MotorConfig
from minitaur_hil.can.emulated_imu import EmulatedImu
from minitaur_hil.can.mit import MitCodec, Special, special_kind

__all__ = ["DeviceHost", "EmulatedImu", "EmulatedMotor", "FirmwareCommand", "FrameEvent", "MotorFaults"]

log = logging.getLogger(__name__)

Firmware = Literal["stm32", "mbed"]
Clock = Callable[[], float]


class FirmwareCommand(NamedTuple):
    """What the firmware drives right now, in the physics frame (zero offset removed)."""

    q_des: float
    qd_des: float
    kp: float
    kd: float
    tau_ff: float
    enabled: bool


@dataclass
class MotorFaults:
    """Fault-injection knobs of one emulated motor (change them at any time)."""

    #: Drop this many of the next replies (decremented per dropped reply).
    drop_next: int = 0
    #: Drop each reply with this probability.
    drop_probability: float = 0.0
    #: Send replies this much later (s, wall clock); later frames on the host are not held up.
    extra_latency_s: float = 0.0
    #: Corrupt replies: "motor_id" (byte 0 names no motor: ID | 0x80), "dlc" (truncated to 4 bytes),
    #: "random" (random bytes, same length).
    corrupt: Literal["motor_id", "dlc", "random"] | None = None
    #: Error code in byte 7 of 8-byte replies (1 over-temperature, 2 over-current, ... 6).
    fault_code: int = 0
    #: A silent motor accepts frames (the command still applies) but never replies.
    silent: bool = False


@dataclass
class MotorCounters:
    commands: int = 0
    specials: int = 0
    replies: int = 0
    dropped: int = 0
    bad_dlc: int = 0
    ignored_in_silence: int = 0
    watchdog_trips: int = 0
    unpowered: int = 0  # frames that arrived while the controller had no power


class EmulatedMotor:
    """One MIT-mode motor controller (Ben Katz firmware, STM32 or mbed profile)."""

    def __init__(
        self,
        config: MotorConfig,
        *,
        firmware: Firmware = "stm32",
        timeout_s: float = 0.025,
        zero_silence_s: float = 1.0,
        clock: Clock = time.monotonic,
        seed: int | None = None,
    ) -> None:
        """
        :param timeout_s: command watchdog; no command for this long in motor mode → kp = kd = τ = 0
            (limp, still enabled). 0 disables it (several mbed copies).
        :param zero_silence_s: STM32 profile: no replies for this long after a set-zero (flash write).
        :param clock: time source (s) for the watchdog and the zero silence; sim time in lockstep.
        """
        self.config = config
        self.codec = MitCodec(config.ranges)
        self.firmware: Firmware = firmware
        self.timeout_s = timeout_s
        self.zero_silence_s = zero_silence_s
        self.clock = clock
        self.faults = MotorFaults()
        self.counters = MotorCounters()
        self.rng = random.Random(seed)
        self.enabled = False
        #: Encoder zero (physics frame); reported position = measured q − zero_offset.
        self.zero_offset = 0.0
        self._q = self._qd = self._tau = 0.0
        self._temperature = 25.0
        self._cmd = (0.0, 0.0, 0.0, 0.0, 0.0)  # p_des (motor frame), v_des, kp, kd, t_ff
        self._t_ff_filt = 0.0
        self._last_command_t = clock()
        self._silent_until = -math.inf
        self._pending_zero = False
        self._watchdog_tripped = False
        #: False between :meth:`power_off` and :meth:`power_on`: the controller hears and says nothing.
        self.powered = True

    # -- power --------------------------------------------------------------------------------------------

    def power_off(self) -> None:
        """Cut the supply: every frame is ignored (counted in ``counters.unpowered``), nothing is sent."""
        self.powered = False

    def power_on(self) -> None:
        """Restore the supply: the firmware boots as after a power cycle, in rest mode with zero commands.
        The STM32 keeps its encoder zero in flash; the mbed copies kept it in RAM, so theirs is lost."""
        self.powered = True
        self.enabled = False
        self._cmd = (0.0, 0.0, 0.0, 0.0, 0.0)
        self._t_ff_filt = 0.0
        self._last_command_t = self.clock()
        self._silent_until = -math.inf
        self._pending_zero = False
        self._watchdog_tripped = False
        if self.firmware == "mbed":
            self.zero_offset = 0.0

    # -- physics hooks ------------------------------------------------------------------------------------

    def set_measured(self, q: float, qd: float, tau: float, temperature: float | None = None) -> None:
        """Encoder angle (rad), velocity (rad/s) and torque estimate (N·m), motor side, physics frame."""
        self._q, self._qd, self._tau = q, qd, tau
        if temperature is not None:
            self._temperature = temperature

    @property
    def measured(self) -> tuple[float, float, float, float]:
        """What ``set_measured`` last set: (q, qd, tau, temperature), physics frame."""
        return (self._q, self._qd, self._tau, self._temperature)

    @property
    def command(self) -> FirmwareCommand:
        """The set-points the firmware drives now (watchdog applied), ``q_des`` in the physics frame."""
        p, v, kp, kd, t = self._active_command(self.clock())
        return FirmwareCommand(p + self.zero_offset, v, kp, kd, t, self.enabled)

    def torque(self, q: float, qd: float, dt: float | None = None) -> float:
        """Firmware PD law ``kp (p_des − θ) + kd (v_des − ω) + τ_ff_filt``, limited to the torque range.

        :param q: physics-frame angle (rad); :param qd: rad/s.
        :param dt: time since the last call (s): advances the feed-forward low-pass (0.1 per 25 µs tick);
            None applies the feed-forward unfiltered (its time constant is 0.24 ms).
        """
        if not self.enabled:
            return 0.0
        p, v, kp, kd, t = self._active_command(self.clock())
        if dt is None:
            self._t_ff_filt = t
        else:
            keep = 0.9 ** (dt / 25e-6)
            self._t_ff_filt = keep * self._t_ff_filt + (1.0 - keep) * t
        tau = kp * (p + self.zero_offset - q) + kd * (v - qd) + self._t_ff_filt
        limit = min(-self.config.ranges.t_min, self.config.ranges.t_max)
        return max(-limit, min(limit, tau))

    def _active_command(self, now: float) -> tuple[float, float, float, float, float]:
        if self.enabled and self.timeout_s > 0 and now - self._last_command_t > self.timeout_s:
            if not self._watchdog_tripped:
                self._watchdog_tripped = True
                self.counters.watchdog_trips += 1
            p, v, _, _, _ = self._cmd
            return (p, v, 0.0, 0.0, 0.0)
        return self._cmd

    # -- CAN side -----------------------------------------------------------------------------------------

    def reply_bytes(self) -> bytes:
        """The reply the firmware would pack now (state at reception)."""
        cfg = self.config
        p = self._q - self.zero_offset
        if cfg.reply_len == 6:
            return self.codec.pack_reply(cfg.can_id, p, self._qd, self._tau)
        raw_t = round((self._temperature - cfg.temperature_offset) / cfg.temperature_scale)
        return self.codec.pack_reply(
            cfg.can_id, p, self._qd, self._tau, max(0, min(255, raw_t)), self.faults.fault_code
        )

    def handle(self, data: bytes | bytearray) -> bytes | None:
        """Process one frame on this motor's ID; return the reply data (None: no reply is sent).

        The reply is packed before the frame takes effect (reply-before-apply).
        """
        if not self.powered:
            self.counters.unpowered += 1
            return None
        now = self.clock()
        if self._pending_zero and now >= self._silent_until:
            self._pending_zero = False
            self.zero_offset = self._q
        if now < self._silent_until:
            self.counters.ignored_in_silence += 1
            return None
        if len(data) != 8:
            self.counters.bad_dlc += 1
            return None
        kind = special_kind(data)
        reply = self.reply_bytes()
        if kind is None:
            self.counters.commands += 1
            self._last_command_t = now
            self._watchdog_tripped = False
            if self.enabled or self.firmware == "stm32":
                self._cmd = self.codec.unpack_command(data)
        else:
            self.counters.specials += 1
            self._last_command_t = now
            if kind is Special.ENTER:
                if not self.enabled and self.firmware == "mbed":
                    self._cmd = self._limp()
                self.enabled = True
            elif kind is Special.EXIT:
                self.enabled = False
                self._cmd = self._limp()  # fsm.c zero_commands on leaving motor mode
            elif self.firmware == "mbed":
                self.zero_offset = self._q  # RAM only, any state, immediate
                reply = self.reply_bytes()
            elif not self.enabled:
                # STM32: menu mode only; the flash write silences the motor, zero applies afterwards.
                self._pending_zero = True
                self._silent_until = now + self.zero_silence_s
                return None
        return reply

    def _limp(self) -> tuple[float, float, float, float, float]:
        return (self._cmd[0], 0.0, 0.0, 0.0, 0.0)


def _std(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


@dataclass(frozen=True, slots=True)
class FrameEvent:
    """What the host just did with one received frame (passed to ``on_after_frame`` callbacks)."""

    arbitration_id: int
    #: Index of the motor the frame was for, or None.
    motor: int | None
    kind: Literal["command", "special", "other", "bad"]
    replied: bool
    #: True once every motor has received an ordinary command since the last full set (lockstep cue).
    full_set: bool


@dataclass
class HostCounters:
    frames: int = 0
    unknown_id: int = 0
    error_frames: int = 0
    extended_or_remote: int = 0
    callback_errors: int = 0
    device_errors: int = 0  # frames a device model failed on (no reply; the host keeps serving)
    imu_frames: int = 0
    recv_errors: int = 0
    by_motor: dict[int, int] = field(default_factory=dict)


class DeviceHost:
    """Serve emulated motors and an IMU on one bus, from one thread (``start()``) or the caller's (``poll``)."""

    def __init__(
        self,
        bus: can.BusABC,
        motors: Sequence[EmulatedMotor],
        imu: EmulatedImu | None = None,
        *,
        bitrate: int | None = None,
    ) -> None:
        """
        :param bitrate: model the wire (bit/s, e.g. 1_000_000): each frame received and each reply takes its
            worst-case frame time, serialised, so replies leave when a real bus would have carried them. Use
            it with ``start()`` (real time); a lockstep ``poll`` would only send them on its next call.
            None (default): replies leave at once.
        """
        self.bus = bus
        self.bitrate = bitrate
        self._wire_free_at = 0.0
        self.motors = list(motors)
        self.imu = imu
        self.counters = HostCounters()
        self._by_id = {m.config.can_id: i for i, m in enumerate(self.motors)}
        self._callbacks: list[Callable[[FrameEvent], None]] = []
        self._since_full: set[int] = set()
        self._delayed: list[tuple[float, int, can.Message]] = []
        self._seq = itertools.count()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False
        self._recv_failed = False
        self.last_callback_error: BaseException | None = None

    def on_after_frame(self, callback: Callable[[FrameEvent], None]) -> None:
        """Call ``callback(event)`` in the host thread after each frame was handled and its reply sent."""
        self._callbacks.append(callback)

    def send_imu(self) -> None:
        """Put the IMU's current sample on the bus."""
        if self.imu is None:
            return
        for msg in self.imu.frames():
            self._send(msg)
            self.counters.imu_frames += 1

    # -- serving ------------------------------------------------------------------------------------------

    def poll(self, timeout: float = 0.0) -> int:
        """Handle every frame available (waiting up to ``timeout`` s for the first); return how many."""
        handled = 0
        wait = self._wait_for(timeout)
        while True:
            try:
                msg = self.bus.recv(timeout=wait)
            except (can.CanError, OSError, ValueError) as exc:
                self.counters.recv_errors += 1
                if self.counters.recv_errors <= 3 or self.counters.recv_errors % 1000 == 0:
                    log.warning("device host: receive failed (%d so far): %s", self.counters.recv_errors, exc)
                self._recv_failed = True
                break
            if msg is None:
                break
            self._handle(msg)
            handled += 1
            wait = 0.0
        self._flush_delayed()
        return handled

    def _wait_for(self, timeout: float) -> float:
        if not self._delayed:
            return timeout
        return max(0.0, min(timeout, self._delayed[0][0] - time.monotonic()))

    def _handle(self, msg: can.Message) -> None:
        c = self.counters
        c.frames += 1
        index: int | None = None
        kind: Literal["command", "special", "other", "bad"] = "other"
        replied = False
        if msg.is_error_frame:
            c.error_frames += 1
            kind = "bad"
        elif msg.is_extended_id or msg.is_remote_frame:
            c.extended_or_remote += 1
            kind = "bad"
        else:
            index = self._by_id.get(msg.arbitration_id)
            if index is None:
                c.unknown_id += 1
            else:
                motor = self.motors[index]
                data = bytes(msg.data)
                kind = "bad" if len(data) != 8 else ("special" if special_kind(data) else "command")
                try:
                    reply = motor.handle(data)
                except Exception:  # a model bug (a NaN to pack): that motor is silent, the bus thread lives
                    reply = None
                    c.device_errors += 1
                    if c.device_errors <= 3 or c.device_errors % 1000 == 0:
                        log.exception(
                            "device host: motor %d failed on a frame (%d so far)", index, c.device_errors
                        )
                if reply is not None:
                    replied = self._reply(motor, reply)
                if kind == "command":
                    self._since_full.add(index)
        full = len(self._since_full) == len(self.motors) and kind == "command"
        if full:
            self._since_full.clear()
        if self._callbacks:
            event = FrameEvent(msg.arbitration_id, index, kind, replied, full)
            for cb in self._callbacks:
                try:
                    cb(event)
                except Exception as exc:  # a physics bug must not kill the bus thread
                    c.callback_errors += 1
                    self.last_callback_error = exc
                    if c.callback_errors <= 3 or c.callback_errors % 1000 == 0:  # no log flood at 500 Hz
                        log.exception(
                            "device host: after-frame callback failed (%d so far)", c.callback_errors
                        )

    def _reply(self, motor: EmulatedMotor, data: bytes) -> bool:
        f, k = motor.faults, motor.counters
        if (
            f.silent
            or f.drop_next > 0
            or (f.drop_probability > 0 and motor.rng.random() < f.drop_probability)
        ):
            if f.drop_next > 0:
                f.drop_next -= 1
            k.dropped += 1
            return False
        if f.corrupt == "motor_id":
            data = bytes((data[0] | 0x80,)) + data[1:]
        elif f.corrupt == "dlc":
            data = data[:4]
        elif f.corrupt == "random":
            data = bytes(motor.rng.getrandbits(8) for _ in range(len(data)))
        msg = _std(motor.config.reply_id, data)
        k.replies += 1
        delay = f.extra_latency_s
        if self.bitrate:
            # the command that caused this reply, then the reply, each occupy the wire in turn
            now = time.monotonic()
            start = max(now, self._wire_free_at) + frame_bits(8) / self.bitrate
            self._wire_free_at = start + frame_bits(len(data)) / self.bitrate
            delay += self._wire_free_at - now
        if delay > 0:
            heapq.heappush(self._delayed, (time.monotonic() + delay, next(self._seq), msg))
        else:
            self._send(msg)
        return True

    def _flush_delayed(self) -> None:
        now = time.monotonic()
        while self._delayed and self._delayed[0][0] <= now:
            self._send(heapq.heappop(self._delayed)[2])

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            log.warning("device host: send failed: %s", exc)

    # -- lifecycle ----------------------------------------------------------------------------------------

    def start(self) -> Self:
        """Serve from a daemon thread until ``close()``."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._serve, name="can-device-host", daemon=True)
            self._thread.start()
        return self

    def _serve(self) -> None:
        while not self._stop.is_set():
            self.poll(timeout=0.05)
            if self._recv_failed:  # a closed or broken bus: do not spin on it
                self._recv_failed = False
                self._stop.wait(0.05)

    def close(self) -> None:
        """Stop the thread (the bus stays open: it belongs to the caller). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
