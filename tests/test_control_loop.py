"""The control loop against the drivers' device models on a virtual bus, in single-thread lockstep
(the light rig, ``can.stand_rig.StandRig``: a robot on a stand, no pybullet). Deterministic and fast; the pybullet
emulator is exercised in test_control_exit_paths.py and test_control_cli.py.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import jsonschema
import numpy as np
import pytest

from minitaur_hil.can.devices import FrameEvent
from minitaur_hil.can.stand_rig import ImuTruth, RigSettings, StandRig
from minitaur_hil.config import RobotConfig, RobotConfigError, parse_robot_config
from minitaur_hil.control.devices import RobotIO, rig_clock, rig_io
from minitaur_hil.control.loop import ControlLoop
from minitaur_hil.control.records import BoundedSink, StepRecord
from minitaur_hil.logs.channels import CHANNELS, timestamp
from minitaur_hil.safety.reasons import ReasonCode


def lockstep_rig(period_s: float, pose: float = 2.0) -> StandRig:
    """The light rig in single-thread lockstep: ``period_s`` of sim time per full command set."""
    return StandRig(RigSettings(step_s=period_s, threaded=False, pose=pose))


def fast_config(**sections: Any) -> RobotConfig:
    base: dict[str, Any] = {
        "mocap": {"required": False},
        "gains": {"stand_ramp_s": 0.1},
        "safestop": {"damping_s": 0.1},
        "rates": {"policy_hz": 50.0, "bus_multiple": 1},
    }
    for key, value in sections.items():
        base[key] = {**base.get(key, {}), **value}
    return parse_robot_config(base)


@pytest.fixture
def rig_loop() -> Iterator[Callable[..., tuple[StandRig, ControlLoop]]]:
    made: list[tuple[StandRig, RobotIO]] = []

    def make(config: RobotConfig | None = None, **kwargs: Any) -> tuple[StandRig, ControlLoop]:
        cfg = config or fast_config()
        rig = lockstep_rig(1.0 / cfg.rates.bus_hz)
        io = rig_io(rig)
        made.append((rig, io))
        clock = rig_clock(rig)
        return rig, ControlLoop(cfg, io, clock, **kwargs)

    yield make
    for rig, io in made:
        io.close()
        rig.close()


def zero_policy(x: np.ndarray) -> np.ndarray:
    assert x.shape == (112,)
    return np.zeros(8)


def test_time_limit_episode_shapes_and_disable(
    rig_loop: Callable[..., tuple[StandRig, ControlLoop]],
) -> None:
    rig, loop = rig_loop()
    result = loop.run_episode(zero_policy, max_steps=20, episode_index=3)
    assert result.reason is ReasonCode.TIME_LIMIT and result.truncated and not result.terminated
    assert result.observations.shape == (21, 12) and result.policy_inputs.shape == (21, 112)
    assert result.actions.shape == (20, 8) and result.rewards.shape == (20,)
    assert np.allclose(np.diff(result.t), 0.02)  # sim-time step stamps at the policy rate
    assert result.safe_stop is not None and result.safe_stop.confirmed
    assert not rig.any_enabled()
    # The stand-up ramp brought the joints to the nominal pose, and the zero action held it.
    assert np.allclose(result.observations[-1, 4:], 2.0, atol=0.05)


def test_bus_multiple_runs_hold_cycles(rig_loop: Callable[..., tuple[StandRig, ControlLoop]]) -> None:
    rig, loop = rig_loop(fast_config(rates={"bus_multiple": 4}))
    result = loop.run_episode(zero_policy, max_steps=10)
    assert result.steps == 10 and np.allclose(np.diff(result.t), 0.02)
    # 10 policy steps × 4 bus cycles + the final tick, on top of the stand-up cycles.
    assert loop.timing.total_cycles >= 41
    assert not rig.any_enabled()


def test_actions_reach_the_motors(rig_loop: Callable[..., tuple[StandRig, ControlLoop]]) -> None:
    _rig, loop = rig_loop(fast_config(legs={"smoothing_episodes": 0}))

    def extend(_: np.ndarray) -> np.ndarray:
        return np.array([0, 0, 0, 0, 0.5, 0.5, 0.5, 0.5], dtype=float)

    result = loop.run_episode(extend, max_steps=40, episode_index=0)
    assert result.smoothing_weight == 0.0
    assert np.allclose(result.observations[-1, 4:], 2.25, atol=0.05)  # extension 2.0 + 0.5 × 0.5 rad


def test_fall_is_terminal(rig_loop: Callable[..., tuple[StandRig, ControlLoop]]) -> None:
    rig, loop = rig_loop()
    rig.set_imu(ImuTruth(roll_at=lambda t: 0.0 if t < 0.3 else 0.7))
    result = loop.run_episode(zero_policy, max_steps=100)
    assert result.reason is ReasonCode.FALL_TILT and result.terminated and not result.truncated
    assert 0 < result.steps < 100 and result.observations.shape[0] == result.steps + 1
    assert abs(result.observations[-1, 0]) > 0.5  # the final state is the fallen one
    assert not rig.any_enabled()


def test_nan_policy_trips_non_finite(rig_loop: Callable[..., tuple[StandRig, ControlLoop]]) -> None:
    rig, loop = rig_loop()
    result = loop.run_episode(lambda x: np.full(8, np.nan), max_steps=10)
    assert result.reason is ReasonCode.NON_FINITE and result.truncated and result.steps == 0
    assert not rig.any_enabled()


def test_operator_stop_mid_episode(rig_loop: Callable[..., tuple[StandRig, ControlLoop]]) -> None:
    rig, loop = rig_loop()
    calls = [0]

    def policy(x: np.ndarray) -> np.ndarray:
        calls[0] += 1
        if calls[0] == 5:
            loop.operator.request("key")
        return np.zeros(8)

    result = loop.run_episode(policy, max_steps=50)
    assert result.reason is ReasonCode.OPERATOR_STOP and result.steps == 5 and result.truncated
    assert result.event is not None and "key" in result.event.message
    assert not rig.any_enabled()


def test_silent_motor_trips_can_timeout_and_still_ends_disabled(
    rig_loop: Callable[..., tuple[StandRig, ControlLoop]],
) -> None:
    rig, loop = rig_loop()
    calls = [0]

    def policy(x: np.ndarray) -> np.ndarray:
        calls[0] += 1
        if calls[0] == 3:
            rig.motors[6].faults.silent = True
        return np.zeros(8)

    result = loop.run_episode(policy, max_steps=50)
    assert result.reason is ReasonCode.CAN_TIMEOUT and result.event is not None and result.event.motor == 6
    assert result.safe_stop is not None and not result.safe_stop.confirmed
    assert result.safe_stop.disabled[6] is False and all(result.safe_stop.disabled[:6])
    assert not rig.any_enabled()  # the silent motor still received its exit frame


def test_joint_limit_command_trip(rig_loop: Callable[..., tuple[StandRig, ControlLoop]]) -> None:
    # Joint limits narrower than the leg model's reach: the shaper clips, the supervisor never sees a bad command.
    _rig, loop = rig_loop(
        fast_config(legs={"joint_min_rad": 1.9, "joint_max_rad": 2.1, "smoothing_episodes": 0})
    )
    result = loop.run_episode(lambda x: np.ones(8), max_steps=20)
    assert result.reason is ReasonCode.TIME_LIMIT and result.joint_limited_steps > 0
    assert np.all(result.observations[:, 4:] <= 2.1 + 0.05)


def test_records_match_the_log_schemas(rig_loop: Callable[..., tuple[StandRig, ControlLoop]]) -> None:
    records: list[StepRecord] = []
    sink = BoundedSink(records.append)
    _rig, loop = rig_loop(sink=sink)
    result = loop.run_episode(zero_policy, max_steps=15)
    sink.close()
    assert [r.step for r in records] == list(range(16)) and sink.drops == 0
    assert records[-1].action is None and all(r.action is not None for r in records[:-1])
    for record in records:
        for topic, message in record.to_messages().items():
            jsonschema.validate({**message, "timestamp": timestamp(0)}, CHANNELS[topic].schema)
    assert np.allclose(np.array([r.obs for r in records]), result.observations)


def test_stand_holds_nominal(rig_loop: Callable[..., tuple[StandRig, ControlLoop]]) -> None:
    rig, loop = rig_loop()
    result = loop.stand(duration_s=0.5)
    assert result.reason is ReasonCode.TIME_LIMIT and result.cycles == 25
    assert loop.status is not None and np.allclose(loop.status.motors.q, 2.0, atol=0.05)
    assert not rig.any_enabled()


def test_trip_record_carries_the_safety_message(
    rig_loop: Callable[..., tuple[StandRig, ControlLoop]],
) -> None:
    records: list[StepRecord] = []
    sink = BoundedSink(records.append)
    rig, loop = rig_loop(sink=sink)
    rig.set_imu(ImuTruth(roll_at=lambda t: 0.0 if t < 0.3 else 0.7))
    result = loop.run_episode(zero_policy, max_steps=100)
    sink.close()
    last = records[-1].to_messages()
    assert last["/safety"]["reason"] == "fall_tilt" and last["/safety"]["level"] == "trip"
    jsonschema.validate({**last["/safety"], "timestamp": timestamp(0)}, CHANNELS["/safety"].schema)
    assert records[-1].step == result.steps and records[-1].action is None


def test_brisk_first_action_with_a_faster_bus_is_not_a_rate_trip(
    rig_loop: Callable[..., tuple[StandRig, ControlLoop]],
) -> None:
    """The first policy target after the stand-up ramp is held for a policy period like every later one: with
    a 200 Hz bus under a 50 Hz policy, a step the shaper allows must not read as a 4x too fast command."""
    _rig, loop = rig_loop(fast_config(rates={"bus_multiple": 4}, legs={"smoothing_episodes": 0}))

    def full_swing(_: np.ndarray) -> np.ndarray:
        return np.array([1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0, -1.0])

    result = loop.run_episode(full_swing, max_steps=5)
    assert result.reason is ReasonCode.TIME_LIMIT, result.event


def _stiff_set_points(rig: StandRig) -> list[np.ndarray]:
    """Every full command set the rig's motors receive with kp > 0, joint side (rad)."""
    sent: list[np.ndarray] = []

    def watch(event: FrameEvent) -> None:
        commands = [m.command for m in rig.motors]
        if event.full_set and all(c.enabled and c.kp > 0 for c in commands):
            sent.append(np.array([c.q_des for c in commands]) * np.array(rig.directions))

    rig.host.on_after_frame(watch)
    return sent


def test_stand_ramp_has_a_lower_bound() -> None:
    """Issue 14.2: stand_ramp_s = 0 made the first stiff set-point the nominal pose."""
    with pytest.raises(RobotConfigError, match=r"gains\.stand_ramp_s: .*0\.1 <= x <= 10\.0"):
        fast_config(gains={"stand_ramp_s": 0.0})


def test_stand_up_set_points_obey_the_rate_limit() -> None:
    """Issue 14.2: from a leg at 1.40 rad the ramp used to jump to 2.0 rad as fast as stand_ramp_s allowed.
    The ramp now lasts until no set-point, the first one included (from the measured pose), moves faster
    than legs.max_rate_rad_s, however short stand_ramp_s is."""
    cfg = fast_config(legs={"max_rate_rad_s": 2.0})
    period = 1.0 / cfg.rates.bus_hz
    rig = lockstep_rig(period, pose=1.4)
    io = rig_io(rig)
    try:
        sent = _stiff_set_points(rig)
        loop = ControlLoop(cfg, io, rig_clock(rig))
        result = loop.stand(duration_s=0.0)
        assert result.reason is ReasonCode.TIME_LIMIT, result.event
        assert not rig.any_enabled()
    finally:
        io.close()
        rig.close()
    steps = np.abs(np.diff(np.array([np.full(8, 1.4), *sent]), axis=0)).max(axis=1)
    resolution = 25.0 / 65535  # the MIT frame's 16-bit position over ±12.5 rad
    assert steps.max() <= 2.0 * period + 2 * resolution, steps.max() / period
    assert np.allclose(sent[-1], 2.0, atol=2 * resolution)
    assert len(sent) >= 0.6 / (2.0 * period)  # 0.6 rad at 2 rad/s: 0.3 s, longer than stand_ramp_s = 0.1 s


def test_stand_up_refuses_a_leg_resting_outside_the_command_range() -> None:
    """A leg resting below joint_min_rad (within the measurement margin) cannot be reached without a jump at a
    200 Hz bus: the stand-up trips command_rate before any stiff set-point is sent, and the motors end disabled."""
    cfg = fast_config(rates={"bus_multiple": 4})
    rig = lockstep_rig(1.0 / cfg.rates.bus_hz, pose=0.35)  # 0.15 rad below joint_min_rad 0.5, margin 0.25
    io = rig_io(rig)
    try:
        sent = _stiff_set_points(rig)
        result = ControlLoop(cfg, io, rig_clock(rig)).run_episode(zero_policy, max_steps=5)
        assert result.reason is ReasonCode.COMMAND_RATE, result.event
        assert result.event is not None and "outside the command range" in result.event.message
        assert sent == [] and not rig.any_enabled()
    finally:
        io.close()
        rig.close()
