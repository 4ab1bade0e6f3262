"""The Minitaur's DC-motor model, fed with MIT-mode impedance commands.

The robot's motors are voltage-driven (PWM) brushless DC motors with a direct drive; Tan et al. (2018)
identified a model in the PWM ("duty cycle") domain: ``pwm = -kp_pwm·(q - q_des) - kd_pwm·q̇``, clipped to
[-1, 1], then a DC motor with back-EMF, a voltage clip and a measured current → torque table
(``docs/reference/minitaur_sim.md`` §6). Our wire protocol is the MIT impedance law, which is torque-domain:
``τ_cmd = kp·(p_des - θ) + kd·(v_des - ω) + t_ff`` with kp in N·m/rad, kd in N·m·s/rad and t_ff in N·m.

Unit mapping (one constant, the no-load stall torque per unit duty cycle on the table's first segment)::

    TORQUE_PER_PWM = TABLE_SLOPE · V_nominal / R = 0.1 N·m/A · 16 V / 0.186 Ω = 8.602 N·m   (per unit pwm)
    pwm            = clip(τ_cmd / TORQUE_PER_PWM, -1, 1)
    kp_pwm         = kp_mit / 8.602      (PWM per rad)       kp_mit = 8.602 · kp_pwm  (N·m/rad)
    kd_pwm         = kd_mit / 8.602      (PWM per rad/s)     kd_mit = 8.602 · kd_pwm  (N·m·s/rad)
    t_ff  (N·m)    adds t_ff / 8.602 to the duty cycle

So the paper's gains (kp = 0.3, kd = 0.003 in PWM units) are kp = 2.58 N·m/rad, kd = 0.0258 N·m·s/rad in an
MIT frame. After the duty cycle the model is the identified one, per sim step:

    V_net   = clip(pwm · V_battery - (Kt + b_viscous) · q̇_true, ±50 V)     back-EMF from the TRUE velocity
    I       = V_net / R
    τ       = sign(I) · interp(|I|, [0..60 A], [0..3.5 N·m]) · strength          table saturates at 3.5 N·m
    τ       = clip(τ, ±torque_limit)
    τ_obs   = clip(Kt · pwm · V_battery / R, ±5.7 N·m)    what the drive reports (ignores back-EMF)

Back-EMF alone gives ≈ 0.1·Kt/R = 0.051 N·m·s/rad of damping on the first table segment, which dominates the
paper's small kd — the compliant behaviour the paper relied on. A disabled motor (rest mode, bridge off)
produces no torque at all; an enabled motor with kp = kd = 0 still brakes through back-EMF (shorted windings).

The PD inputs (θ, ω) may be delayed (``pd_latency``); the caller passes them in. All arrays are float64 of
length 8, in the direction-corrected joint frame (see ``world.py``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

NOMINAL_VOLTAGE_V = 16.0
RESISTANCE_OHM = 0.186
TORQUE_CONSTANT_NM_PER_A = 0.0954
VOLTAGE_CLIP_V = 50.0
OBSERVED_TORQUE_LIMIT_NM = 5.7
TABLE_CURRENT_A = np.array([0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0])
TABLE_TORQUE_NM = np.array([0.0, 1.0, 1.9, 2.45, 3.0, 3.25, 3.5])
TABLE_SLOPE_NM_PER_A = float(TABLE_TORQUE_NM[1] / TABLE_CURRENT_A[1])
#: N·m of stall torque per unit duty cycle in the linear range: the MIT ↔ PWM gain factor (8.602).
TORQUE_PER_PWM_NM = TABLE_SLOPE_NM_PER_A * NOMINAL_VOLTAGE_V / RESISTANCE_OHM
MAX_TORQUE_NM = float(TABLE_TORQUE_NM[-1])


def mit_gain_to_pwm(gain_mit: float) -> float:
    """An MIT gain (N·m/rad or N·m·s/rad) expressed in the PWM domain (duty cycle per rad or per rad/s)."""
    return gain_mit / TORQUE_PER_PWM_NM


def pwm_gain_to_mit(gain_pwm: float) -> float:
    """A PWM-domain gain (the Minitaur code's and the paper's units) expressed as an MIT gain."""
    return gain_pwm * TORQUE_PER_PWM_NM


@dataclass
class MotorParameters:
    """Per-robot motor parameters; the randomiser changes these between episodes."""

    battery_voltage_v: float = NOMINAL_VOLTAGE_V
    viscous_damping: float = 0.0
    torque_limit_nm: float = MAX_TORQUE_NM
    strength: FloatArray | None = None  # per-motor ratio; None = all 1


class DcMotorModel:
    """Torque computation for the 8 motors, once per sim step.

    The kernel works on Python lists of 8 floats: for arrays this short, plain float arithmetic costs a
    fraction of numpy's per-call overhead, and this runs 1000 times per simulated second.
    """

    def __init__(self, params: MotorParameters | None = None) -> None:
        self.params = params or MotorParameters()
        self.set_parameters(self.params)

    def set_parameters(self, params: MotorParameters) -> None:
        self.params = params
        v = params.battery_voltage_v
        self._v = v
        self._emf = TORQUE_CONSTANT_NM_PER_A + params.viscous_damping
        self._obs_gain = TORQUE_CONSTANT_NM_PER_A * v / RESISTANCE_OHM
        self._strength = [1.0] * 8 if params.strength is None else [float(x) for x in params.strength]
        self._limit = min(params.torque_limit_nm, MAX_TORQUE_NM)

    def torques_list(
        self,
        q_pd: list[float],
        qd_pd: list[float],
        qd_true: list[float],
        q_des: list[float],
        qd_des: list[float],
        kp: list[float],
        kd: list[float],
        tau_ff: list[float],
        enabled: list[float],
    ) -> tuple[list[float], list[float], list[float]]:
        """Applied torque, observed torque (N·m) and winding current (A) per motor; ``enabled`` 1.0/0.0."""
        v_batt, emf, obs_gain, limit = self._v, self._emf, self._obs_gain, self._limit
        strength = self._strength
        inv_r = 1.0 / RESISTANCE_OHM
        tau_out = [0.0] * 8
        obs_out = [0.0] * 8
        cur_out = [0.0] * 8
        for j in range(8):
            if enabled[j] == 0.0:
                continue  # bridge off: no torque, no current, nothing observed
            pwm = (
                kp[j] * (q_des[j] - q_pd[j]) + kd[j] * (qd_des[j] - qd_pd[j]) + tau_ff[j]
            ) / TORQUE_PER_PWM_NM
            pwm = min(max(pwm, -1.0), 1.0)
            v_net = min(max(pwm * v_batt - emf * qd_true[j], -VOLTAGE_CLIP_V), VOLTAGE_CLIP_V)
            current = v_net * inv_r
            tau = min(_table_torque(abs(current)) * strength[j], limit)
            tau_out[j] = tau if current >= 0.0 else -tau
            obs_out[j] = min(max(obs_gain * pwm, -OBSERVED_TORQUE_LIMIT_NM), OBSERVED_TORQUE_LIMIT_NM)
            cur_out[j] = current
        return tau_out, obs_out, cur_out

    def torques(
        self,
        q_pd: FloatArray,
        qd_pd: FloatArray,
        qd_true: FloatArray,
        q_des: FloatArray,
        qd_des: FloatArray,
        kp: FloatArray,
        kd: FloatArray,
        tau_ff: FloatArray,
        enabled: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`torques_list` for numpy arrays: applied and observed torque (N·m)."""
        tau, obs, _ = self.torques_list(
            q_pd.tolist(),
            qd_pd.tolist(),
            qd_true.tolist(),
            q_des.tolist(),
            qd_des.tolist(),
            kp.tolist(),
            kd.tolist(),
            tau_ff.tolist(),
            enabled.tolist(),
        )
        return np.array(tau), np.array(obs)


class OverheatGuard:
    """Tan et al.'s overheat protection: a motor above 2.45 N·m for more than 1 s outputs 0 until reset."""

    TORQUE_NM = 2.45
    TIME_S = 1.0

    def __init__(self, sim_dt_s: float) -> None:
        self._limit_steps = self.TIME_S / sim_dt_s
        self._counts = [0] * 8
        self.tripped = [False] * 8

    def reset(self) -> None:
        self._counts = [0] * 8
        self.tripped = [False] * 8

    def apply(self, tau: list[float]) -> list[float]:
        """The torques after protection (call once per sim step)."""
        counts, tripped, out = self._counts, self.tripped, list(tau)
        for j in range(8):
            counts[j] = counts[j] + 1 if abs(tau[j]) > self.TORQUE_NM else 0
            if counts[j] > self._limit_steps:
                tripped[j] = True
            if tripped[j]:
                out[j] = 0.0
        return out


_TABLE_I: list[float] = TABLE_CURRENT_A.tolist()
_TABLE_T: list[float] = TABLE_TORQUE_NM.tolist()
_TABLE_STEP_A = _TABLE_I[1] - _TABLE_I[0]
_TABLE_SLOPES = [(_TABLE_T[k + 1] - _TABLE_T[k]) / _TABLE_STEP_A for k in range(len(_TABLE_I) - 1)]
assert all(abs(b - a - _TABLE_STEP_A) < 1e-12 for a, b in itertools.pairwise(_TABLE_I)), "uniform table"


def _table_torque(current_abs: float) -> float:
    """The current → torque table (linear between 10 A points, flat beyond 60 A), like ``np.interp``."""
    k = int(current_abs / _TABLE_STEP_A)
    if k >= len(_TABLE_SLOPES):
        return _TABLE_T[-1]
    return _TABLE_T[k] + _TABLE_SLOPES[k] * (current_abs - _TABLE_I[k])
