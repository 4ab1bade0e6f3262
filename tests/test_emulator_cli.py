"""``minitaur-hil emulate``: in-process through CliRunner, and as its own process reached over socketcand and
the control channel, as a user would run it."""

from __future__ import annotations

import json
import math
import signal
import uuid
from collections.abc import Iterator
from typing import Any

import pytest
from typer.testing import CliRunner

from minitaur_hil.can.config import default_motor_configs
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
from minitaur_hil.can.spec import open_bus
from minitaur_hil.cli.main import app
from minitaur_hil.mocap.urls import open_source
from tests.helpers import start_emulator_process, wait_until

runner = CliRunner()
HOLD = [MotorCommand.hold(math.pi / 2, 8.6, 0.13)] * 8


def _json_line(text: str) -> dict[str, Any]:
    for line in text.splitlines():
        if line.startswith("{"):
            info: dict[str, Any] = json.loads(line)
            return info
    raise AssertionError(f"no JSON line in output: {text!r}")


def test_emulate_prints_where_to_connect() -> None:
    name = f"virtual:{uuid.uuid4().hex}"
    result = runner.invoke(
        app,
        [
            "emulate",
            "--can",
            name,
            "--clock",
            "lockstep",
            "--natnet-port",
            "0",
            "--control-port",
            "0",
            "--duration",
            "0.2",
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    info = _json_line(result.output)
    assert info["can"] == name
    assert info["natnet"].startswith("natnet://127.0.0.1:")
    assert info["control"].startswith("127.0.0.1:")
    assert info["clock"] == "lockstep"


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--can", "virtual:x", "--terrain", "lava"], "allowed: flat"), (["--can", "bogus"], "bad bus spec")],
)
def test_emulate_rejects_bad_settings_with_a_usage_error(args: list[str], message: str) -> None:
    result = runner.invoke(app, ["emulate", *args, "--duration", "0.1"])
    assert result.exit_code == 2
    assert message in result.output


def test_control_commands_fail_cleanly_without_an_emulator() -> None:
    result = runner.invoke(app, ["emulate", "status", "--control", "127.0.0.1:1"])
    assert result.exit_code == 1
    assert "no emulator control channel" in result.output


@pytest.fixture(scope="module")
def emulator_process() -> Iterator[dict[str, Any]]:
    """``python -m minitaur_hil emulate`` in its own process: socketcand + NatNet + control, lockstep."""
    proc, info = start_emulator_process(
        "--can", "socketcand:127.0.0.1:0", "--clock", "lockstep", "--natnet-port", "0", "--control-port", "0"
    )
    yield {**info, "proc": proc}
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def test_separate_process_serves_the_motor_bus_and_natnet(emulator_process: dict[str, Any]) -> None:
    spec = emulator_process["can"]
    assert spec.startswith("socketcand:127.0.0.1:")
    bus = open_bus(spec)
    try:
        motors = MotorBus(bus, default_motor_configs(), reply_timeout_s=0.5)
        motors.enable(timeout_s=1.0)
        with open_source(emulator_process["natnet"]) as mocap:
            for _ in range(20):
                states = motors.cycle(HOLD)
            sample = wait_until(lambda: mocap.latest("minitaur"), what="a mocap sample")
        assert all(s.fresh for s in states)
        assert states[0].q == pytest.approx(math.pi / 2, abs=0.1)
        assert 0.13 < sample.pos[2] < 0.18

        control = emulator_process["control"]
        result = runner.invoke(
            app, ["emulate", "fault", "fault_code", "1", "--motor", "FL-L", "--control", control]
        )
        assert result.exit_code == 0, result.output
        assert motors.cycle(HOLD)[0].fault == 1
        result = runner.invoke(app, ["emulate", "status", "--control", control, "--json"])
        status = json.loads(result.output)
        assert status["faults"]["motors"]["FL-L"]["fault_code"] == 1
        assert status["control_steps"] >= 20
        assert runner.invoke(app, ["emulate", "fault", "clear", "--control", control]).exit_code == 0
        assert motors.cycle(HOLD)[0].fault == 0
        result = runner.invoke(app, ["emulate", "fault", "gremlins", "1", "--control", control])
        assert result.exit_code == 2 and "knobs" in result.output
        assert runner.invoke(app, ["emulate", "push", "220", "--control", control]).exit_code == 0
        for _ in range(60):
            motors.cycle(HOLD)
        assert (
            abs(
                json.loads(runner.invoke(app, ["emulate", "status", "--control", control, "--json"]).output)[
                    "roll"
                ]
            )
            > 1.0
        )
        assert runner.invoke(app, ["emulate", "reset", "--control", control]).exit_code == 0
        motors.disable()
    finally:
        bus.shutdown()
    proc = emulator_process["proc"]
    proc.send_signal(signal.SIGTERM)  # stops as cleanly as Ctrl-C: exit status 0
    assert proc.wait(timeout=20) == 0
