"""The operator flow: the pre-flight table, the reset prompt (Enter / s / r), --auto-reset only in emulation."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from minitaur_hil.can.config import default_motor_configs
from minitaur_hil.config import parse_robot_config
from minitaur_hil.control.loop import ControlLoop
from minitaur_hil.control.opened_robot import OpenedRobot, open_robot
from minitaur_hil.control.operator_flow import (
    ResetChoice,
    RunStopError,
    parse_reset_answer,
    reset_prompt,
    run_episodes,
)
from minitaur_hil.control.preflight import bus_load, run_preflight, worst_case_frame_bits
from minitaur_hil.control.reset_command import ResetCommand
from tests.emulated_robot import robot_fixtures

pytest.importorskip("pybullet")


BASE: dict[str, Any] = {
    "gains": {"stand_ramp_s": 0.1},
    "safestop": {"damping_s": 0.1},
    "episode": {"max_steps": 5},
}

config, robot, fresh = robot_fixtures(BASE)


def zeros(_: np.ndarray) -> np.ndarray:
    return np.zeros(8)


def test_answers() -> None:
    assert parse_reset_answer("") is ResetChoice.CONTINUE
    assert parse_reset_answer(" S ") is ResetChoice.STOP
    assert parse_reset_answer("r") is ResetChoice.PREFLIGHT
    assert parse_reset_answer("x") is None


def test_frame_budget() -> None:
    # docs/reference/can_bus_budget.md §1
    assert worst_case_frame_bits(8) == 135 and worst_case_frame_bits(6) == 115


def test_preflight_passes_on_a_healthy_emulator(fresh: OpenedRobot) -> None:
    report = run_preflight(fresh)
    assert report.ok, report.failures
    names = [row.name for row in report.rows]
    for expected in ("motors reply", "IMU live", "mocap live", "calibration loaded", "bus load"):
        assert expected in names
    assert 0.05 < bus_load(fresh) < 0.3  # 16 frames × ~130 bit × 50 Hz + IMU on 1 Mbit/s


def test_preflight_names_a_silent_motor(fresh: OpenedRobot) -> None:
    assert fresh.emulator is not None
    fresh.emulator.set_fault("silent", True, "FR-L")
    report = run_preflight(fresh)
    assert not report.ok
    row = next(r for r in report.rows if r.name == "motors reply")
    assert not row.ok and "FR-L" in row.detail


def test_preflight_forgives_one_late_cycle_but_not_a_silent_motor(fresh: OpenedRobot) -> None:
    """One cycle whose replies a loaded computer made late (here: each motor's next reply is lost) is not a
    silent motor: each motor must answer 3 times within a few more cycles. A silent one still fails."""
    assert fresh.emulator is not None
    fresh.emulator.set_fault("drop_replies", 1)
    row = next(r for r in run_preflight(fresh).rows if r.name == "motors reply")
    assert row.ok and "8/8" in row.detail, row.detail
    fresh.emulator.set_fault("drop_replies", 2, "BL-R")
    fresh.emulator.set_fault("silent", True, "FR-L")
    row = next(r for r in run_preflight(fresh).rows if r.name == "motors reply")
    assert not row.ok and "FR-L" in row.detail and "BL-R" not in row.detail, row.detail


def test_preflight_bus_load_limit(fresh: OpenedRobot) -> None:
    tight = dataclasses.replace(fresh, config=config(bus={"max_load": 0.05}))
    row = next(r for r in run_preflight(tight).rows if r.name == "bus load")
    assert not row.ok


def test_preflight_fails_a_motor_that_reports_no_temperature() -> None:
    """Issue 14.1: "not reported" used to pass. A motor on 6-byte replies (no temperature byte) fails the check
    while a limit is configured, and the row says how to proceed; with the check switched off it passes."""
    motors = [m.model_dump() for m in default_motor_configs()]
    motors[5]["reply_len"] = 6
    with open_robot(parse_robot_config({**BASE, "motors": motors})) as session:
        row = next(r for r in run_preflight(session).rows if r.name == "motor temperature")
        assert not row.ok and "FR-R" in row.detail and 'motor_temperature_max_c = "off"' in row.detail
        switched_off = {**BASE, "motors": motors, "safety": {"motor_temperature_max_c": "off"}}
        off = dataclasses.replace(session, config=parse_robot_config(switched_off))
        row = next(r for r in run_preflight(off).rows if r.name == "motor temperature")
        assert row.ok, row.detail


def test_preflight_names_a_hot_motor(fresh: OpenedRobot) -> None:
    cool = next(r for r in run_preflight(fresh).rows if r.name == "motor temperature")
    assert cool.ok and "limit 80.0" in cool.detail
    strict = dataclasses.replace(fresh, config=config(safety={"motor_temperature_max_c": 20.0}))
    row = next(r for r in run_preflight(strict).rows if r.name == "motor temperature")
    assert not row.ok and "too hot" in row.detail and "FL-L" in row.detail


def test_prompt_enter_rerun_preflight_then_stop(fresh: OpenedRobot) -> None:
    loop = ControlLoop(fresh.config, fresh.io, fresh.clock)
    asked: list[str] = []
    answers = iter(["", "r", "s"])

    def ask(text: str) -> str:
        asked.append(text)
        return next(answers)

    run = run_episodes(fresh, loop, zeros, 5, ask=ask, say=lambda text: None)
    assert len(run.results) == 2 and run.stopped_by_operator
    assert len(run.preflights) == 2  # before the first episode, and on 'r'
    assert "time limit reached" in asked[0] and "press Enter for episode 1" in asked[0]
    assert all(not m.enabled for m in fresh.emulator.motors)  # type: ignore[union-attr]


def test_prompt_says_what_ended_the_episode(fresh: OpenedRobot) -> None:
    loop = ControlLoop(config(safety={"fall_pitch_rad": 1e-4}), fresh.io, fresh.clock)
    result = loop.run_episode(zeros)
    text = reset_prompt(result, 1)
    assert "fall_tilt" in text and "terminal: a fall" in text and "Enter" in text


def test_auto_reset_runs_all_episodes(fresh: OpenedRobot) -> None:
    loop = ControlLoop(fresh.config, fresh.io, fresh.clock)
    run = run_episodes(
        fresh, loop, zeros, 3, auto_reset=True, first_index=7, ask=lambda t: "s", say=lambda t: None
    )
    assert [r.index for r in run.results] == [7, 8, 9]


def test_auto_reset_refused_on_hardware(fresh: OpenedRobot) -> None:
    hardware = dataclasses.replace(fresh, emulator=None)
    loop = ControlLoop(fresh.config, fresh.io, fresh.clock)
    with pytest.raises(RunStopError, match="emulator only"):
        run_episodes(hardware, loop, zeros, 1, auto_reset=True)


def test_watchdog_margin_on_hardware(fresh: OpenedRobot) -> None:
    # Treated as hardware (no emulator): a 50 Hz bus leaves no margin to the motors' 25 ms watchdog.
    slow = dataclasses.replace(fresh, emulator=None)
    row = next(r for r in run_preflight(slow).rows if r.name == "command rate vs motor watchdog")
    assert not row.ok and "bus_multiple >= 2" in row.detail
    fast = dataclasses.replace(fresh, emulator=None, config=config(rates={"bus_multiple": 4}))
    row = next(r for r in run_preflight(fast).rows if r.name == "command rate vs motor watchdog")
    assert row.ok


def test_key_stop_ends_one_episode_ctrl_c_at_the_prompt_ends_the_run(fresh: OpenedRobot) -> None:
    loop = ControlLoop(fresh.config, fresh.io, fresh.clock)
    calls = [0]

    def policy(_: np.ndarray) -> np.ndarray:
        calls[0] += 1
        if calls[0] == 2:
            loop.operator.request("key")
        return np.zeros(8)

    prompts: list[str] = []

    def ask(text: str) -> str:
        prompts.append(text)
        loop.operator.request("ctrl-c")  # pressed while the prompt waits
        return ""

    run = run_episodes(fresh, loop, policy, 3, ask=ask, say=lambda text: None)
    assert run.results[0].reason.value == "operator_stop" and len(prompts) == 1
    assert len(run.results) == 1 and run.stopped_by_operator


def test_emulator_records_validate_against_the_log_schemas(fresh: OpenedRobot) -> None:
    import jsonschema

    from minitaur_hil.control.records import BoundedSink, StepRecord
    from minitaur_hil.logs.channels import CHANNELS
    from minitaur_hil.logs.codec import encode_message

    records: list[StepRecord] = []
    sink = BoundedSink(records.append)
    loop = ControlLoop(fresh.config, fresh.io, fresh.clock, sink=sink)
    result = loop.run_episode(zeros)
    sink.close()
    topics: set[str] = set()
    for record in records:
        for topic, message in record.to_messages().items():
            # As the log writes it: the encoder adds the timestamps.
            jsonschema.validate(json.loads(encode_message(message, 0)), CHANNELS[topic].schema)
            topics.add(topic)
    assert {
        "/motors",
        "/imu",
        "/mocap",
        "/base_pose",
        "/robot_scene",
        "/tf",
        "/observation",
        "/action",
        "/reward",
        "/timing",
    } <= topics
    assert np.isfinite(result.x).all()  # a tracked mocap pose at every step
    # The base pose in Foxglove's own PoseInFrame is the mocap pose, for its 3D panel.
    last = records[-1].to_messages()
    position = last["/base_pose"]["pose"]["position"]
    assert [position[k] for k in "xyz"] == last["/mocap"]["pos"] and last["/base_pose"]["frame_id"] == "world"
    # Each step's pose carries the age the loop judged it by (lockstep: in sim time; a 120 Hz stream at 50 Hz
    # steps is at most one mocap frame old when used).
    ages = [r.to_messages()["/mocap"]["age_s"] for r in records if r.pose is not None]
    assert len(ages) == len(records) and all(0.0 <= a <= 1 / 120 + 1e-6 for a in ages)


# -- a reset command instead of the prompt (issue 24.3) --------------------------------------------------------


def _never_asked(text: str) -> str:
    raise AssertionError(f"the operator was asked: {text}")


def test_a_reset_command_replaces_the_prompt_and_the_preflight_checks_its_work(
    fresh: OpenedRobot, tmp_path: Path
) -> None:
    log = tmp_path / "resets"
    loop = ControlLoop(config(), fresh.io, fresh.clock)
    said: list[str] = []
    run = run_episodes(
        fresh, loop, zeros, 3, ask=_never_asked, say=said.append,
        reset_command=ResetCommand(f"echo reset >> {log}"),
    )  # fmt: skip
    assert len(run.results) == 3 and not run.stopped_by_operator
    assert log.read_text().splitlines() == ["reset", "reset"]  # between episodes, not before the first
    assert len(run.preflights) == 3 and all(p.ok for p in run.preflights)  # the first, then one per reset
    assert sum("reset command done" in s for s in said) == 2


def test_a_failing_reset_command_brings_the_prompt_back(fresh: OpenedRobot) -> None:
    loop = ControlLoop(config(), fresh.io, fresh.clock)
    said: list[str] = []
    asked: list[str] = []

    def ask(text: str) -> str:
        asked.append(text)
        return "s"

    run = run_episodes(
        fresh, loop, zeros, 3, ask=ask, say=said.append,
        reset_command=ResetCommand("echo the gantry is stuck >&2; exit 3"),
    )  # fmt: skip
    assert len(run.results) == 1 and len(asked) == 1 and "press Enter for episode 1" in asked[0]
    failure = next(s for s in said if "reset command failed" in s)
    assert "(exit 3)" in failure and "the gantry is stuck" in failure


def test_a_preflight_that_fails_after_the_reset_command_brings_the_prompt_back(fresh: OpenedRobot) -> None:
    assert fresh.emulator is not None
    emulator = fresh.emulator
    loop = ControlLoop(config(), fresh.io, fresh.clock)
    said: list[str] = []
    asked: list[str] = []

    def policy(x: np.ndarray) -> np.ndarray:
        emulator.set_fault("mocap_occluded", True)  # the markers are covered during episode 0
        return np.zeros(8)

    def ask(text: str) -> str:
        asked.append(text)
        return "s"

    run_episodes(fresh, loop, policy, 3, ask=ask, say=said.append, reset_command=ResetCommand("true"))
    assert len(asked) == 1
    assert any("After the reset command the pre-flight failed" in s and "mocap live" in s for s in said), said


def test_a_reset_command_that_hangs_times_out_to_the_prompt() -> None:
    outcome = ResetCommand("sleep 30", timeout_s=0.2).run()
    assert not outcome.ok and "timed out after 0.2 s" in outcome.message
    with pytest.raises(ValueError, match="empty"):
        ResetCommand("  ")


def test_a_reset_command_beside_auto_reset_is_refused(fresh: OpenedRobot) -> None:
    loop = ControlLoop(config(), fresh.io, fresh.clock)
    with pytest.raises(RunStopError, match="choose one"):
        run_episodes(fresh, loop, zeros, 1, auto_reset=True, reset_command=ResetCommand("true"))
