"""Physics of the emulated Minitaur, driven directly (no CAN): standing, trotting, pushes, determinism.

Each test runs seconds of simulated time at 1 kHz; the module stays well under a minute of CPU.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from minitaur_hil.emulator.motor_model import (
    TORQUE_PER_PWM_NM,
    DcMotorModel,
    MotorParameters,
    OverheatGuard,
    mit_gain_to_pwm,
    pwm_gain_to_mit,
)
from minitaur_hil.emulator.randomization import RandomizationRanges, sample_variation
from minitaur_hil.emulator.terrain import TerrainSpec
from minitaur_hil.emulator.world import MinitaurWorld, WorldConfig

HOLD_KP = pwm_gain_to_mit(1.0)
HOLD_KD = pwm_gain_to_mit(0.015)
PAPER_KP = pwm_gain_to_mit(0.3)
PAPER_KD = pwm_gain_to_mit(0.003)
ONES = np.ones(8)
ZEROS = np.zeros(8)


@pytest.fixture(scope="module")
def world() -> Iterator[MinitaurWorld]:
    w = MinitaurWorld(WorldConfig())
    yield w
    w.close()


def hold(w: MinitaurWorld, angles: np.ndarray, kp: float = HOLD_KP, kd: float = HOLD_KD) -> None:
    w.command(angles, ZEROS, np.full(8, kp), np.full(8, kd), ZEROS, ONES)


def legs_to_motors(swing: np.ndarray, extension: np.ndarray) -> np.ndarray:
    """The new-generation leg model (docs/reference/minitaur_sim.md §10)."""
    m = np.zeros(8)
    for i in range(4):
        s = (-1) ** (i // 2)
        m[2 * i] = extension[i] - s * swing[i]
        m[2 * i + 1] = extension[i] + s * swing[i]
    return m


# ------------------------------------------------------------------------------------------- motor model


def test_gain_mapping_is_the_linear_stall_torque_per_duty_cycle() -> None:
    assert math.isclose(TORQUE_PER_PWM_NM, 0.1 * 16.0 / 0.186)
    assert pwm_gain_to_mit(0.3) == pytest.approx(2.58, abs=0.01)
    assert mit_gain_to_pwm(pwm_gain_to_mit(0.003)) == pytest.approx(0.003)


def test_motor_model_linear_range_back_emf_and_saturation() -> None:
    model = DcMotorModel(MotorParameters())
    q = np.zeros(8)
    v = np.zeros(8)
    # 0.1 rad error at kp = 2.58 N·m/rad -> τ_cmd 0.258 N·m, inside the first table segment: τ ≈ τ_cmd at rest.
    tau, observed = model.torques(q, v, v, np.full(8, 0.1), v, np.full(8, PAPER_KP), v, v, ONES)
    assert tau == pytest.approx(np.full(8, 0.258), abs=2e-3)
    assert observed == pytest.approx(tau * 0.954, rel=1e-3)  # Kt/0.1: the drive ignores the table
    # Moving at 10 rad/s with zero command: back-EMF brakes with Kt·ω/R · 0.1 N·m/A = 0.513 N·m.
    tau, observed = model.torques(q, v, np.full(8, 10.0), v, v, v, v, v, ONES)
    assert tau == pytest.approx(np.full(8, -0.513), abs=2e-3)
    assert observed == pytest.approx(np.zeros(8))
    # Full duty cycle at stall: 86 A lies beyond the table, torque saturates at 3.5 N·m.
    tau, _ = model.torques(q, v, v, v, v, v, v, np.full(8, 100.0), ONES)
    assert tau == pytest.approx(np.full(8, 3.5))
    # A disabled motor produces nothing, whatever the command and speed.
    tau, _ = model.torques(q, v, np.full(8, 10.0), np.full(8, 1.0), v, np.full(8, 50.0), v, v, ZEROS)
    assert tau == pytest.approx(np.zeros(8))


def test_battery_voltage_and_strength_scale_the_torque() -> None:
    weak = DcMotorModel(MotorParameters(battery_voltage_v=8.0, strength=np.full(8, 0.5)))
    v = np.zeros(8)
    tau, _ = weak.torques(v, v, v, np.full(8, 0.1), v, np.full(8, PAPER_KP), v, v, ONES)
    assert tau == pytest.approx(np.full(8, 0.258 * 0.5 * 0.5), abs=2e-3)


# ------------------------------------------------------------------------------------------- the world


def test_reset_pose_closed_chain_and_stand_for_5_s(world: MinitaurWorld) -> None:
    world.reset()
    assert world.q == pytest.approx(np.full(8, math.pi / 2), abs=0.15)  # reference §5: motors at π/2
    assert world.toe_gap_m() < 1e-3
    z_start = world.base_pose()[0][2]
    assert 0.14 < z_start < 0.18  # reference: base z ≈ 0.157 m at motor angles π/2
    hold(world, np.full(8, math.pi / 2))
    heights = []
    for _ in range(250):  # 5 s at 50 Hz
        world.step(20)
        heights.append(world.base_pose()[0][2])
        roll, pitch, _, _ = world.imu()
        assert abs(roll) < 0.05 and abs(pitch) < 0.05
    assert max(heights) - min(heights) < 0.01
    assert world.toe_gap_m() < 1e-3
    assert world.sim_time == pytest.approx(5.0)
    # holding its weight heats the windings a little (I²R), and only a little in 5 s
    assert np.all(world.temperature_c > 25.0) and np.all(world.temperature_c < 40.0)


def test_paper_gains_are_compliant_but_still_stand(world: MinitaurWorld) -> None:
    world.reset()
    hold(world, np.full(8, 2.0))
    world.step(2000)
    stiff = world.base_pose()[0][2]
    stiff_q = world.q.copy()
    hold(world, np.full(8, 2.0), PAPER_KP, PAPER_KD)
    world.step(3000)
    soft = world.base_pose()[0][2]
    assert 0.12 < soft < stiff - 0.01  # sags under its own weight: the compliance of the paper's low gains
    assert np.all(world.q < stiff_q)  # the legs fold back towards the body
    roll, pitch, _, _ = world.imu()
    assert abs(roll) < 0.1 and abs(pitch) < 0.1


def test_open_loop_trot_moves_forward(world: MinitaurWorld) -> None:
    world.reset()
    x0 = world.base_pose()[0][0]
    phase = np.array([0.0, math.pi, math.pi, 0.0])  # diagonal pairs FL+BR, BL+FR
    freq, swing_amp, ext_amp, duration = 2.0, 0.3, 0.3, 3.0
    for k in range(round(duration * 50)):
        theta = 2 * math.pi * freq * k * 0.02 + phase
        # positive swing moves the toe backward; extend the leg while it moves back (stance)
        hold(world, legs_to_motors(swing_amp * np.sin(theta), 2.0 + ext_amp * np.cos(theta)))
        world.step(20)
    speed = (world.base_pose()[0][0] - x0) / duration
    roll, pitch, _, _ = world.imu()
    assert speed > 0.15, f"open-loop trot speed {speed:.3f} m/s"
    assert abs(roll) < 0.5 and abs(pitch) < 0.5


@pytest.mark.parametrize(("force_n", "topples"), [(20.0, False), (220.0, True)])
def test_lateral_push_for_half_a_second(world: MinitaurWorld, force_n: float, topples: bool) -> None:
    world.reset()
    hold(world, np.full(8, math.pi / 2))
    world.step(500)
    world.push((0.0, force_n, 0.0), 0.5)
    max_roll = 0.0
    for _ in range(150):
        world.step(20)
        max_roll = max(max_roll, abs(world.imu()[0]))
    final_roll = abs(world.imu()[0])
    if topples:
        assert final_roll > 1.5  # on its side or back
    else:
        assert max_roll < 0.4 and final_roll < 0.05


def _run(seed: int, ranges: RandomizationRanges) -> np.ndarray:
    with MinitaurWorld(WorldConfig(terrain=TerrainSpec.parse("blocks:10"))) as w:
        rng = np.random.default_rng(seed)
        w.reset(sample_variation(ranges, rng), rng)
        trace = []
        for k in range(50):
            hold(w, np.full(8, 1.7 + 0.3 * math.sin(k * 0.3)))
            w.step(20)
            trace.append(np.concatenate([w.q, w.qd, w.base_pose()[0]]))
        return np.array(trace)


def test_lockstep_repeats_exactly_for_a_seed() -> None:
    ranges = RandomizationRanges.minitaur_v0()
    a, b = _run(3, ranges), _run(3, ranges)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, _run(4, ranges))


def test_randomisation_draws_under_the_seed() -> None:
    ranges = RandomizationRanges.minitaur_v0()
    v1 = sample_variation(ranges, np.random.default_rng(7))
    v2 = sample_variation(ranges, np.random.default_rng(7))
    assert v1.base_mass_scale == v2.base_mass_scale and v1.foot_friction == v2.foot_friction
    assert 0.8 <= v1.base_mass_scale <= 1.2 and 14.8 <= v1.motor.battery_voltage_v <= 16.8
    nominal = sample_variation(RandomizationRanges(), np.random.default_rng(7))
    assert nominal.base_mass_scale == 1.0 and nominal.motor.battery_voltage_v == 16.0


def test_observation_latency_delays_the_motor_readings() -> None:
    ranges = RandomizationRanges(observation_latency_s=(0.005, 0.005), pd_latency_s=(0.0, 0.0))
    with MinitaurWorld(WorldConfig(settle_s=0.0)) as w:
        w.reset(sample_variation(ranges, np.random.default_rng(0)))
        hold(w, np.full(8, 2.2))
        truth = []
        for _ in range(30):
            w.step(1)
            truth.append(w.q.copy())
            observed, _ = w.observed_motors()
            if len(truth) > 5:
                assert observed == pytest.approx(truth[-6], abs=1e-12)
        assert not np.allclose(truth[-1], truth[-6])  # the joints were moving, so the delay is visible


@pytest.mark.parametrize("spec", ["slope:10", "slope:-8", "blocks:20", "steps:0.03"])
def test_terrains_build_and_the_robot_stands_on_them(spec: str) -> None:
    with MinitaurWorld(WorldConfig(terrain=TerrainSpec.parse(spec), self_collision=False)) as w:
        w.reset(rng=np.random.default_rng(1))
        hold(w, np.full(8, math.pi / 2))
        w.step(500)
        z = w.base_pose()[0][2] - w.ground_height
        roll, pitch, _, _ = w.imu()
        assert 0.12 < z < 0.2 and abs(roll) < 0.1 and abs(pitch) < 0.1
        if spec.startswith("steps"):
            assert w.ground_height == pytest.approx(0.12)


def test_terrain_spec_errors_name_the_allowed_values() -> None:
    with pytest.raises(ValueError, match="allowed: flat"):
        TerrainSpec.parse("lava")
    with pytest.raises(ValueError, match="±30"):
        TerrainSpec.parse("slope:45")
    assert str(TerrainSpec.parse("steps")) == "steps:0.03"


def test_overheat_protection_cuts_a_motor_held_above_2_45_nm_for_1_s() -> None:
    guard = OverheatGuard(sim_dt_s=0.001)
    hot = [3.0, 2.0, 3.0, 2.0, 3.0, 2.0, 3.0, 2.0]
    out = hot
    for _ in range(1000):  # 1.0 s at 1 kHz: not yet "more than" 1 s
        out = guard.apply(hot)
    assert out == hot
    assert guard.apply(hot) == [0.0, 2.0] * 4  # cut until the next reset
    assert guard.apply([0.5] * 8) == [0.0, 0.5] * 4
    guard.reset()
    assert guard.apply([0.5] * 8) == [0.5] * 8


def test_no_artefact_self_contacts_at_rest(world: MinitaurWorld) -> None:
    import pybullet as pb

    world.reset()
    hold(world, np.full(8, math.pi / 2))
    world.step(200)
    contacts = pb.getContactPoints(world.robot, world.robot, physicsClientId=world._client)
    # motor housings on the chassis and the two lower legs pinned at each toe touch by construction
    pairs = {(min(c[3], c[4]), max(c[3], c[4])) for c in contacts}
    assert not pairs & {(-1, m) for m in world._motor_ids}
    toes = [sorted((world._knee_ids[2 * k], world._knee_ids[2 * k + 1])) for k in range(4)]
    assert not pairs & {(a, b) for a, b in toes}


def test_latency_in_whole_and_fractional_sim_steps() -> None:
    from minitaur_hil.emulator.latency import delay_in_steps, interpolate

    assert delay_in_steps(0.003, 0.001) == (3, 0.0)  # not (2, 0.99999...): 0.003 / 0.001 < 3 in floats
    steps, frac = delay_in_steps(0.0025, 0.001)
    assert steps == 2 and frac == pytest.approx(0.5)
    with pytest.raises(ValueError, match="latency"):
        delay_in_steps(1.0, 0.001)
    ring = [[float(i)] * 8 for i in range(128)]
    assert interpolate(ring, 10, 0.5) == [9.5] * 8  # halfway to the older entry


def test_held_until_enabled_stays_in_the_start_pose_then_lets_go() -> None:
    """The separate emulator on the bench (issue 24.1): switched off, it is held where the reset put it (as an
    operator holds a robot), so pre-flight sees the start pose; enabled, it is let go; disabled again it falls
    as a real one would, until the next reset holds it again."""
    with MinitaurWorld(WorldConfig(held_until_enabled=True)) as w:
        w.reset()
        assert w.held
        start_pos, start_q = w.base_pose()[0], w.q.copy()
        w.command(start_q, ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)  # limp and disabled, as before an enable
        w.step(2000)  # 2 s: unheld, it sags onto its legs (the z 0.049 m)
        assert w.held and w.sim_time == pytest.approx(2.0)
        assert w.base_pose()[0] == pytest.approx(start_pos, abs=1e-9) and w.q == pytest.approx(start_q)
        assert w.imu()[:2] == pytest.approx((0.0, 0.0), abs=0.02)
        hold(w, start_q, PAPER_KP, PAPER_KD)  # enabled: let go, standing on its own
        w.step(500)
        assert not w.held and 0.10 < w.base_pose()[0][2] < 0.2
        w.command(w.q, ZEROS, ZEROS, ZEROS, ZEROS, ZEROS)  # disabled again: nobody holds it now
        w.step(2000)
        assert not w.held and w.base_pose()[0][2] < start_pos[2] - 0.05
        w.reset()
        assert w.held and w.base_pose()[0] == pytest.approx(start_pos, abs=1e-6)


def test_not_held_by_default_a_limp_robot_sags() -> None:
    with MinitaurWorld(WorldConfig()) as w:
        w.reset()
        z0 = w.base_pose()[0][2]
        w.step(2000)
        assert not w.held and w.base_pose()[0][2] < z0 - 0.05
