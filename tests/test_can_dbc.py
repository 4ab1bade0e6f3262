"""The DBC files describe exactly what goes on the wire: every frame the drivers send (and every frame the
device models answer) decodes with cantools to the values that were sent, within one LSB."""

from __future__ import annotations

import math
import random

import can
import pytest

from minitaur_hil.can.config import MitRanges, MotorConfig, default_motor_configs
from minitaur_hil.can.dbc import SHIPPED, load_shipped, load_text, mit_dbc_text, shipped_texts
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.mit import MitCodec
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
from minitaur_hil.can.spec import open_bus
from minitaur_hil.can.stand_rig import RigSettings, StandRig
from minitaur_hil.resources import read_data_text

LSB = {
    "p_des": 25 / 65535,
    "v_des": 100 / 4095,
    "kp": 500 / 4095,
    "kd": 5 / 4095,
    "t_ff": 36 / 4095,
    "position": 25 / 65535,
    "velocity": 100 / 4095,
    "torque": 36 / 4095,
}


def test_shipped_files_are_the_generated_ones() -> None:
    for name, text in shipped_texts().items():
        assert read_data_text("drivers", name) == text, f"drivers/{name} is stale: regenerate it"
    assert set(SHIPPED) == set(shipped_texts())


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout=0.0)) is not None:
        out.append(m)
    return out


def motor_side(cfg: MotorConfig, c: MotorCommand) -> dict[str, float]:
    r, d = cfg.ranges, cfg.direction
    clamp = lambda x, lo, hi: min(max(x, lo), hi)
    return {
        "p_des": clamp(d * c.q + cfg.offset, r.p_min, r.p_max),
        "v_des": clamp(d * c.qd, r.v_min, r.v_max),
        "kp": clamp(c.kp, r.kp_min, r.kp_max),
        "kd": clamp(c.kd, r.kd_min, r.kd_max),
        "t_ff": clamp(d * c.tau, r.t_min, r.t_max),
    }


def test_every_frame_sent_decodes_within_one_lsb() -> None:
    mit, special = load_shipped("mit_motor.dbc"), load_shipped("mit_special.dbc")
    imu_db = load_shipped("imu.dbc")
    rng = random.Random(7)
    # no dynamics: the devices hold what is set here, so each reply can be checked against it
    with StandRig(RigSettings(zero_silence_s=0.01, physics=False)) as robot:
        for m in robot.motors:
            m.set_measured(
                rng.uniform(-12, 12), rng.uniform(-40, 40), rng.uniform(-15, 15), rng.uniform(20, 60)
            )
        robot.imu.set_measured(0.2, -0.1, 0.5, -0.5, 3.0)
        bus, sniffer = open_bus(robot.spec), open_bus(robot.spec)
        configs = robot.motor_configs
        by_id = {m.can_id: m for m in configs}
        checked = {"command": 0, "special": 0, "reply": 0, "imu": 0}
        specials_seen: list[str] = []
        motors = MotorBus(bus, configs, reply_timeout_s=0.05, imu=Imu())

        def check(frames: list[can.Message], sent: list[MotorCommand] | None) -> None:
            for f in frames:
                data = bytes(f.data)
                if f.arbitration_id in by_id and data[:7] == b"\xff" * 7:
                    msg = special.get_message_by_frame_id(f.arbitration_id)
                    specials_seen.append(str(msg.decode(data, decode_choices=True)["code"]))
                    checked["special"] += 1
                elif f.arbitration_id in by_id:
                    decoded = mit.decode_message(f.arbitration_id, data)
                    if sent is not None:
                        cfg = by_id[f.arbitration_id]
                        expected = motor_side(cfg, sent[configs.index(cfg)])
                        for key, value in expected.items():
                            # truncation: at most one LSB below what was asked (p capped at 0xFFFE)
                            assert decoded[key] == pytest.approx(value, abs=LSB[key] * 1.01 + 1e-9), key
                    checked["command"] += 1
                elif f.arbitration_id == 0:
                    decoded = mit.decode_message(0, data)
                    dev = robot.motors[[m.can_id for m in configs].index(decoded["motor_id"])]
                    q, qd, tau, temp = dev.measured
                    # the reply is packed before the command applies: the state at reception, in the
                    # motor's zeroed frame; its values are within one LSB of the device's
                    assert decoded["position"] == pytest.approx(
                        q - dev.zero_offset, abs=LSB["position"] * 1.01
                    )
                    assert decoded["velocity"] == pytest.approx(qd, abs=LSB["velocity"] * 1.01)
                    assert decoded["torque"] == pytest.approx(tau, abs=LSB["torque"] * 1.01)
                    assert decoded["temperature"] == pytest.approx(temp, abs=0.51)
                    checked["reply"] += 1
                elif f.arbitration_id in (0x05, 0x11, 0x22, 0x32):
                    decoded = imu_db.decode_message(f.arbitration_id, data)
                    if f.arbitration_id == 0x22:
                        assert decoded["roll"] == pytest.approx(math.degrees(robot.imu.roll), abs=2**-7)
                        assert decoded["pitch"] == pytest.approx(math.degrees(robot.imu.pitch), abs=2**-7)
                    checked["imu"] += 1

        try:
            motors.enable()
            check(drain(sniffer), None)
            for _ in range(60):
                cmds = [
                    MotorCommand(
                        q=rng.uniform(-14, 14),
                        qd=rng.uniform(-60, 60),
                        kp=rng.uniform(-1, 600),
                        kd=rng.uniform(-0.5, 6),
                        tau=rng.uniform(-20, 20),
                    )
                    for _ in configs
                ]
                motors.cycle(cmds)
                robot.host.send_imu()
                check(drain(sniffer), cmds)
            motors.disable()
            check(drain(sniffer), None)
            for _ in range(5):
                motors.cycle([MotorCommand.limp()] * 8)
                check(drain(sniffer), [MotorCommand.limp()] * 8)
            for m in robot.motors[:1]:
                m.set_measured(0.3, 0.0, 0.0, 30.0)
            motors.zero(["FL-L"], timeout_s=2.0)
            check(drain(sniffer), None)
        finally:
            motors.close()
            bus.shutdown()
            sniffer.shutdown()
    assert checked["command"] >= 500 and checked["reply"] >= 40 and checked["imu"] >= 20
    assert specials_seen.count("ENTER_MOTOR_MODE") == 8 and specials_seen.count("EXIT_MOTOR_MODE") == 8
    assert specials_seen.count("SET_ZERO") == 1


def test_reply_values_decode_within_one_lsb_both_variants() -> None:
    rng = random.Random(3)
    for dbc, reply_len in (("mit_motor.dbc", 8), ("mit_motor_reply6.dbc", 6)):
        db = load_shipped(dbc)
        codec = MitCodec(MitRanges())
        for _ in range(300):
            p, v, t = rng.uniform(-12.5, 12.5), rng.uniform(-50, 50), rng.uniform(-18, 18)
            temp, err = rng.randint(0, 255), rng.randint(0, 6)
            data = codec.pack_reply(12, p, v, t, temp if reply_len == 8 else None, err)
            d = db.decode_message(0, data, decode_choices=False)
            assert d["motor_id"] == 12
            assert d["position"] == pytest.approx(p, abs=LSB["position"] * 1.01)
            assert d["velocity"] == pytest.approx(v, abs=LSB["velocity"] * 1.01)
            assert d["torque"] == pytest.approx(t, abs=LSB["torque"] * 1.01)
            if reply_len == 8:
                assert d["temperature"] == temp and d["error"] == err


def test_mixed_ranges_share_a_reply_id_through_multiplexing() -> None:
    fast = MitRanges(v_min=-76.0, v_max=76.0, t_min=-12.0, t_max=12.0)
    motors = [MotorConfig(name="a", can_id=8), MotorConfig(name="b", can_id=9, ranges=fast)]
    db = load_text(mit_dbc_text(motors))
    codec_b = MitCodec(fast)
    d = db.decode_message(0, codec_b.pack_reply(9, 1.0, 70.0, -11.0, 40, 0))
    assert d["motor_id"] == 9
    assert d["velocity_9"] == pytest.approx(70.0, abs=152 / 4095) and d["torque_9"] == pytest.approx(
        -11.0, abs=0.006
    )


def test_default_dbc_matches_default_configs() -> None:
    db = load_shipped("mit_motor.dbc")
    ids = sorted(m.frame_id for m in db.messages if m.name.startswith("MIT_CMD_"))
    assert ids == [m.can_id for m in default_motor_configs()]
