"""DBC text for the MIT motor frames and the CAN IMU, generated from the device configuration.

The shipped files in ``drivers/`` are this module's output for the default configuration (a test checks
that they match); ``bus monitor`` and the tests build a database for the configuration actually in use.

Usage::

    from minitaur_hil.can.dbc import load_shipped, mit_dbc_text
    db = load_shipped("mit_motor.dbc")              # cantools.database.Database
    text = mit_dbc_text(default_motor_configs())    # same text, for any motor set

cantools is imported lazily (``load_*``), so the drivers' control path never needs it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from minitaur_hil.can.config import ImuConfig, MotorConfig

if TYPE_CHECKING:
    from cantools.database import Database

SHIPPED = ("mit_motor.dbc", "mit_motor_reply6.dbc", "mit_special.dbc", "imu.dbc")

_HEADER = 'VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: HOST MOTOR IMU\n\n'


def _ident(name: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in name).upper()


def _num(x: float) -> str:
    return repr(float(x)) if x != int(x) else str(int(x))


def _sig(
    name: str,
    start: int,
    length: int,
    signed: bool,
    scale: float,
    offset: float,
    lo: float,
    hi: float,
    unit: str,
    receiver: str,
    big_endian: bool = True,
) -> str:
    order = "0" if big_endian else "1"
    sign = "-" if signed else "+"
    return (
        f" SG_ {name} : {start}|{length}@{order}{sign} ({_num(scale)},{_num(offset)}) "
        f'[{_num(lo)}|{_num(hi)}] "{unit}" {receiver}\n'
    )


def mit_dbc_text(motors: Sequence[MotorConfig], *, reply_len: int | None = None) -> str:
    """Commands (one message per motor) and replies (one per reply ID) for ``motors``.

    Motors sharing a reply ID with different ranges get a reply multiplexed on ``motor_id`` (byte 0).
    ``reply_len`` overrides the per-motor reply length (6 for the mbed-firmware variant).
    """
    out = [_HEADER]
    for m in motors:
        r = m.ranges
        out.append(f"BO_ {m.can_id} MIT_CMD_{_ident(m.name)}: 8 HOST\n")
        out.append(_sig("p_des", 7, 16, False, r.p_span / 0xFFFF, r.p_min, r.p_min, r.p_max, "rad", "MOTOR"))
        out.append(
            _sig(
                "v_des",
                23,
                12,
                False,
                (r.v_max - r.v_min) / 0xFFF,
                r.v_min,
                r.v_min,
                r.v_max,
                "rad/s",
                "MOTOR",
            )
        )
        out.append(
            _sig(
                "kp",
                27,
                12,
                False,
                (r.kp_max - r.kp_min) / 0xFFF,
                r.kp_min,
                r.kp_min,
                r.kp_max,
                "Nm/rad",
                "MOTOR",
            )
        )
        out.append(
            _sig(
                "kd",
                47,
                12,
                False,
                (r.kd_max - r.kd_min) / 0xFFF,
                r.kd_min,
                r.kd_min,
                r.kd_max,
                "Nms/rad",
                "MOTOR",
            )
        )
        out.append(
            _sig("t_ff", 51, 12, False, (r.t_max - r.t_min) / 0xFFF, r.t_min, r.t_min, r.t_max, "Nm", "MOTOR")
        )
        out.append("\n")
    by_reply: dict[int, list[MotorConfig]] = {}
    for m in motors:
        by_reply.setdefault(m.reply_id, []).append(m)
    comments = []
    error_signals: list[tuple[int, str]] = []
    for reply_id, group in sorted(by_reply.items()):
        length = reply_len or max(m.reply_len for m in group)
        name = "MIT_REPLY" if reply_id == 0 else f"MIT_REPLY_{reply_id:X}"
        out.append(f"BO_ {reply_id} {name}: {length} MOTOR\n")
        same = all(
            m.ranges == group[0].ranges
            and m.temperature_scale == group[0].temperature_scale
            and m.temperature_offset == group[0].temperature_offset
            for m in group
        )
        variants = [("", "", group[0])] if same else [(f"_{m.can_id}", f"m{m.can_id}", m) for m in group]
        mux = "" if same else " M"
        out.append(f' SG_ motor_id{mux} : 7|8@0+ (1,0) [0|255] "" HOST\n')
        for suffix, tag, m in variants:
            r = m.ranges
            t = f" {tag}" if tag else ""
            out.append(
                _sig(
                    f"position{suffix}{t}",
                    15,
                    16,
                    False,
                    r.p_span / 0xFFFF,
                    r.p_min,
                    r.p_min,
                    r.p_max,
                    "rad",
                    "HOST",
                )
            )
            out.append(
                _sig(
                    f"velocity{suffix}{t}",
                    31,
                    12,
                    False,
                    (r.v_max - r.v_min) / 0xFFF,
                    r.v_min,
                    r.v_min,
                    r.v_max,
                    "rad/s",
                    "HOST",
                )
            )
            out.append(
                _sig(
                    f"torque{suffix}{t}",
                    35,
                    12,
                    False,
                    (r.t_max - r.t_min) / 0xFFF,
                    r.t_min,
                    r.t_min,
                    r.t_max,
                    "Nm",
                    "HOST",
                )
            )
            if length == 8:
                ts, to = m.temperature_scale, m.temperature_offset
                out.append(
                    _sig(
                        f"temperature{suffix}{t}",
                        55,
                        8,
                        False,
                        ts,
                        to,
                        min(to, to + 255 * ts),
                        max(to, to + 255 * ts),
                        "degC",
                        "HOST",
                    )
                )
                error_signals.append((reply_id, f"error{suffix}"))
                out.append(_sig(f"error{suffix}{t}", 63, 8, False, 1, 0, 0, 255, "", "HOST"))
        out.append("\n")
        comments.append(
            f'CM_ BO_ {reply_id} "Reply of motors {", ".join(m.name for m in group)}: state at reception, '
            f"packed before the command is applied; byte 0 = the replying motor's CAN ID.\";\n"
        )
    for m in motors:
        comments.append(
            f'CM_ BO_ {m.can_id} "MIT impedance command to motor {m.name} (motor side units).";\n'
        )
    out.extend(comments)
    errors = "".join(
        f'VAL_ {reply_id} {sig} 0 "NO_ERROR" 1 "OVER_TEMPERATURE" 2 "OVER_CURRENT" 3 "OVER_VOLTAGE" '
        '4 "UNDER_VOLTAGE" 5 "ENCODER_FAULT" 6 "PHASE_CURRENT_UNBALANCE" ;\n'
        for reply_id, sig in error_signals
    )
    out.append(errors)
    return "".join(out)


def mit_special_dbc_text(motors: Sequence[MotorConfig]) -> str:
    """The special frames (enter/exit motor mode, set zero) on each motor's command ID.

    They share the command ID with the impedance command, so they live in their own database: decode a
    frame against this one when its bytes 0..6 are all 0xFF.
    """
    out = [_HEADER]
    for m in motors:
        out.append(f"BO_ {m.can_id} MIT_SPECIAL_{_ident(m.name)}: 8 HOST\n")
        out.append(' SG_ magic : 7|56@0+ (1,0) [0|72057594037927935] "" MOTOR\n')
        out.append(' SG_ code : 63|8@0+ (1,0) [0|255] "" MOTOR\n\n')
    for m in motors:
        out.append(f'VAL_ {m.can_id} code 252 "ENTER_MOTOR_MODE" 253 "EXIT_MOTOR_MODE" 254 "SET_ZERO" ;\n')
    return "".join(out)


def imu_dbc_text(imu: ImuConfig) -> str:
    """EulerAngles, RateOfTurn, SampleTime, StatusWord and Error frames of the Xsens-style CAN IMU."""
    big = imu.byte_order == "big"
    starts = (7, 23, 39) if big else (0, 16, 32)
    s32 = 7 if big else 0
    deg, rad = 2.0**-7, 2.0**-9
    out = [_HEADER]
    out.append(f"BO_ {imu.euler_id} EulerAngles: 6 IMU\n")
    for name, start, hi in zip(("roll", "pitch", "yaw"), starts, (180, 90, 180), strict=True):
        out.append(_sig(name, start, 16, True, deg, 0, -hi, hi, "deg", "HOST", big))
    out.append(f"\nBO_ {imu.rate_id} RateOfTurn: 6 IMU\n")
    for name, start in zip(("gyr_x", "gyr_y", "gyr_z"), starts, strict=True):
        out.append(_sig(name, start, 16, True, rad, 0, -64, 64, "rad/s", "HOST", big))
    out.append(f"\nBO_ {imu.sample_time_id} SampleTime: 4 IMU\n")
    out.append(_sig("sample_time", s32, 32, False, 1e-4, 0, 0, 429496.7295, "s", "HOST", big))
    out.append(f"\nBO_ {imu.status_id} StatusWord: 4 IMU\n")
    out.append(_sig("status_word", s32, 32, False, 1, 0, 0, 4294967295, "", "HOST", big))
    out.append(f"\nBO_ {imu.error_id} Error: 1 IMU\n")
    out.append(_sig("error", s32, 8, False, 1, 0, 0, 255, "", "HOST", big))
    out.append(
        f'\nCM_ BO_ {imu.status_id} "bit 0: self-test ok, bit 1: orientation filter valid.";\n'
        f'CM_ BO_ {imu.error_id} "0x01: output buffer overflow.";\n'
    )
    return "".join(out)


def load_text(text: str) -> Database:
    """Parse DBC text with cantools (imported here: the control path never needs it)."""
    import cantools

    db: Any = cantools.database.load_string(text, database_format="dbc")
    return db  # type: ignore[no-any-return]


def load_shipped(filename: str) -> Database:
    """Load one of the shipped DBC files from ``drivers/`` (works installed and in a checkout)."""
    from minitaur_hil.resources import read_data_text

    return load_text(read_data_text("drivers", filename))


def shipped_texts() -> dict[str, str]:
    """What each shipped DBC file must contain: this module's output for the default configuration."""
    from minitaur_hil.can.config import default_motor_configs

    motors = default_motor_configs()
    return {
        "mit_motor.dbc": mit_dbc_text(motors),
        "mit_motor_reply6.dbc": mit_dbc_text(motors, reply_len=6),
        "mit_special.dbc": mit_special_dbc_text(motors),
        "imu.dbc": imu_dbc_text(ImuConfig()),
    }
