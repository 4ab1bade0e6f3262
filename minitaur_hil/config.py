"""The robot's configuration: one TOML file, validated, with errors that name the field and its allowed range.

A robot file describes one robot at the bench (or the built-in emulator)::

    name = "bench-minitaur"
    mode = "hardware"                      # "emulator" | "hardware"
    calibration = "calibration/bench.toml"

    [bus]                                  # the motor/IMU CAN bus ([[buses]] for several, see BusConfig)
    spec = "socketcan:can0"
    [mocap]
    url = "natnet://192.168.1.10:1510"
    body = "minitaur"
    [rates]
    policy_hz = 50.0
    bus_multiple = 4                       # bus cycles per policy step (200 Hz bus)
    [gains]  /  [legs]  /  [reward]  /  [safety]  /  [safestop]  /  [episode]

Every section is optional; the defaults are the paper's set-up in the emulator. ``load_robot_config(None)`` is the
built-in emulator. Motors and IMU are the drivers' own models (``minitaur_hil.can.config.MotorConfig`` and
``ImuConfig``): a ``[[motors]]`` array of 8 tables in leg-model order (FL-L, FL-R, BL-L, BL-R, FR-L, FR-R, BR-L,
BR-R) and an ``[imu]`` table; omitted, they are ``default_motor_configs()`` and ``ImuConfig()``.

Units: angles rad, rates rad/s, time s, lengths m, gains N·m/rad and N·m·s/rad (MIT frame units), temperature °C.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import annotated_types
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from minitaur_hil.can.config import ImuConfig, MotorConfig, check_unique_ids, default_motor_configs
from minitaur_hil.rl.config import canonical_hash  # no torch there: safe on the robot

__all__ = [
    "BusConfig",
    "EmulatorSettings",
    "EpisodeConfig",
    "GainsConfig",
    "LegConfig",
    "MocapConfig",
    "RatesConfig",
    "RewardConfig",
    "RobotConfig",
    "RobotConfigError",
    "SafeStopConfig",
    "SafetyConfig",
    "config_hash",
    "load_robot_config",
    "parse_robot_config",
]


class RobotConfigError(ValueError):
    """A robot file that cannot be used. ``problems`` holds one line per bad field, each naming the field."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = problems
        super().__init__(f"invalid robot config {source}:\n  " + "\n  ".join(problems))


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class BusConfig(_Section):
    """One CAN bus. A single bus carries all 8 motors and the IMU; with several (``[[buses]]``), each lists its
    ``motors`` by name and exactly one carries the IMU."""

    name: str = Field(default="main", min_length=1, description="a label for tables and errors")
    motors: list[str] = Field(default_factory=list, description="motor names on this bus; empty = all 8")
    imu: bool = Field(default=True, description="the IMU is on this bus")
    spec: str = Field(default="virtual:minitaur", description="bus spec for minitaur_hil.can.spec.open_bus")
    bitrate: int = Field(
        default=1_000_000, ge=125_000, le=1_000_000, description="bit/s; bus-load check only"
    )
    reply_timeout_s: float = Field(
        default=0.004, gt=0, le=0.1, description="deadline for all replies of one cycle, s"
    )
    imu_rate_hz: float = Field(
        default=200.0, ge=0.0, le=2000.0, description="IMU samples per second on this bus (bus-load check)"
    )
    max_load: float = Field(
        default=0.8, gt=0, le=1.0, description="pre-flight refuses a bus load above this fraction"
    )


class MocapConfig(_Section):
    """Where the base pose comes from. ``url`` None in emulator mode = the emulator's own NatNet server."""

    url: str | None = Field(default=None, description="natnet://, natnet+multicast:// or vicon:// URL")
    body: str = Field(
        default="minitaur", min_length=1, description="rigid body name (or numeric id) of the robot base"
    )
    required: bool = Field(
        default=True, description="False: run without mocap (stand only); mocap watchdogs off"
    )


class RatesConfig(_Section):
    """Loop rates. The bus cycles ``bus_multiple`` times per policy step, holding the last set-points."""

    policy_hz: float = Field(
        default=50.0, ge=1.0, le=1000.0, description="policy (MDP) rate, Hz; the paper's 50"
    )
    bus_multiple: int = Field(default=1, ge=1, le=20, description="bus cycles per policy step")
    overrun_fraction: float = Field(
        default=1.0,
        gt=0,
        le=2.0,
        description="a cycle whose work exceeds this fraction of the bus period is an overrun",
    )

    @property
    def bus_hz(self) -> float:
        return self.policy_hz * self.bus_multiple


class GainsConfig(_Section):
    """MIT impedance gains for walking and standing (N·m/rad, N·m·s/rad).

    The paper's kp = 0.3, kd = 0.003 are pybullet PWM units; ×8.6 N·m per unit duty (docs/reference/minitaur_sim.md §6) gives
    the defaults here, which the emulator maps back to the same PWM gains.
    """

    kp: float = Field(default=2.58, ge=0.0, le=50.0, description="walking stiffness, N·m/rad")
    kd: float = Field(default=0.0258, ge=0.0, le=5.0, description="walking damping, N·m·s/rad")
    stand_ramp_s: float = Field(
        default=1.0,
        ge=0.1,
        le=10.0,
        description="shortest time to ramp from the measured pose to nominal, s; a far pose takes longer "
        "(the ramp never moves a set-point faster than legs.max_rate_rad_s)",
    )


class LegConfig(_Section):
    """Leg model: action → swing/extension → motor angles (see robot.legs), and joint/rate limits."""

    nominal_swing_rad: float = Field(default=0.0, ge=-1.0, le=1.0)
    nominal_extension_rad: float = Field(default=2.0, ge=0.5, le=3.0)
    swing_scale_rad: float = Field(
        default=0.5, gt=0.0, le=1.5, description="swing change at |action| = 1, rad"
    )
    extension_scale_rad: float = Field(
        default=0.5, gt=0.0, le=1.5, description="extension change at |action| = 1, rad"
    )
    joint_min_rad: float = Field(
        default=0.5, ge=-3.5, le=3.5, description="lowest commanded motor angle, rad"
    )
    joint_max_rad: float = Field(
        default=3.2, ge=-3.5, le=3.5, description="highest commanded motor angle, rad"
    )
    max_rate_rad_s: float = Field(
        default=15.0, gt=0.0, le=200.0, description="largest commanded motor speed, rad/s"
    )
    smoothing_episodes: int = Field(
        default=50, ge=0, le=10_000, description="episodes with action smoothing (paper: 50)"
    )
    smoothing_initial: float = Field(
        default=0.8,
        ge=0.0,
        lt=1.0,
        description="low-pass weight on the previous target in episode 0, fading to 0",
    )

    @model_validator(mode="after")
    def _joint_range_ordered(self) -> LegConfig:
        if self.joint_min_rad >= self.joint_max_rad:
            raise ValueError(
                f"legs.joint_min_rad ({self.joint_min_rad}) must be below legs.joint_max_rad ({self.joint_max_rad})"
            )
        return self


class RewardConfig(_Section):
    """The paper's reward r = w1 v − w2 |ä| − w3 |roll| − w4 Σ_front max(q̄ − q_i, 0), terms as in robot.mdp,
    and a joint-limit cost − w5 Σ_m (e_m / margin)² (e_m: motor m's measured angle past the joint limits).

    ``forward = "velocity"`` (the default) makes the forward term w1 · Δx/Δt in m/s (Δt = 1/policy_hz): at
    the paper's weights a 0.5 m/s upright trot then earns about 0.5 per step, far above its roll and
    action-acceleration penalties, so walking is the optimum. ``forward = "displacement"`` is the paper's
    literal w1 · Δx per step in m; in the emulator standing still outscores a 0.56 m/s trot under it (the
    forward term, 0.011 per step, is below the trot's roll penalty), see the README's "The MDP".
    """

    forward: Literal["velocity", "displacement"] = Field(
        default="velocity",
        description="forward term: 'velocity' Δx/Δt in m/s (default), 'displacement' Δx per step in m (paper)",
    )
    forward_clip_m_s: float = Field(
        default=2.0,
        gt=0.0,
        le=100.0,
        description="|Δx/Δt| is clipped to this before weighting, m/s (bounds a mocap glitch's reward)",
    )
    w_forward: float = Field(default=1.0, ge=0.0, le=100.0)
    w_accel: float = Field(default=0.05, ge=0.0, le=100.0)
    w_roll: float = Field(default=0.5, ge=0.0, le=100.0)
    w_front: float = Field(default=1.0, ge=0.0, le=100.0)
    front_threshold_rad: float = Field(default=-0.3, ge=-3.2, le=3.2, description="q̄, rad")
    w_joint_limit: float = Field(
        default=2.0,
        ge=0.0,
        le=100.0,
        description="joint-limit cost per motor where the joint_limit watchdog trips; it grows as the square "
        "of the way from the edge of the commandable range (nominal extension ± extension and swing scale, "
        "inside legs.joint_min_rad/joint_max_rad) to the trip angle (0 inside, not in the paper); 0 = off",
    )
    accel_norm: Literal["mean_abs", "sum_abs", "l2"] = Field(
        default="mean_abs", description="norm of ä (not in the paper)"
    )
    front_angle: Literal["neg_swing", "swing"] = Field(
        default="neg_swing",
        description="which front-leg angle q_i is: −swing (toe forward positive) or swing",
    )


class EpisodeConfig(_Section):
    max_steps: int = Field(
        default=500, ge=1, le=100_000, description="time limit in policy steps (500 = 10 s at 50 Hz)"
    )


class SafetyConfig(_Section):
    """Watchdog thresholds (safety.supervisor). A ``None`` temperature limit disables that check."""

    fall_roll_rad: float = Field(default=0.5, gt=0.0, le=1.6, description="|roll| beyond this is a fall")
    fall_pitch_rad: float = Field(default=0.5, gt=0.0, le=1.6, description="|pitch| beyond this is a fall")
    min_base_height_m: float = Field(
        default=0.08, ge=0.0, le=1.0, description="mocap base z below this is a fall"
    )
    roll_limit_rad: float = Field(
        default=0.8, gt=0.0, le=3.2, description="hard roll limit, checked in every mode"
    )
    joint_margin_rad: float = Field(
        default=0.25,
        ge=0.0,
        le=1.0,
        description="measured angles may exceed legs.joint_* by this before a trip",
    )
    max_command_rate_rad_s: float = Field(
        default=25.0,
        gt=0.0,
        le=500.0,
        description="commanded motor speed beyond this trips (legs.max_rate_rad_s clamps)",
    )
    motor_temperature_max_c: float | None = Field(
        default=80.0,
        ge=20.0,
        le=150.0,
        description='a motor reading hotter trips; "off" (None) only for motors without a temperature byte',
    )
    can_timeout_cycles: int = Field(
        default=3, ge=1, le=1000, description="consecutive missed replies of one motor"
    )
    imu_timeout_s: float = Field(default=0.05, gt=0.0, le=5.0, description="IMU sample older than this trips")
    mocap_max_age_s: float = Field(
        default=0.1, gt=0.0, le=5.0, description="mocap pose older than this trips"
    )
    mocap_untracked_steps: int = Field(
        default=5, ge=1, le=1000, description="consecutive untracked poses before a trip"
    )
    workspace_x_m: tuple[float, float] = Field(
        default=(-1.5, 4.0),
        description="allowed mocap x range (min, max), m; emulator default ±12 m",
    )
    workspace_y_m: tuple[float, float] = Field(
        default=(-1.5, 1.5),
        description="allowed mocap y range (min, max), m; emulator default ±12 m",
    )
    overrun_streak: int = Field(
        default=5, ge=1, le=10_000, description="consecutive loop overruns before a trip"
    )
    link_loss_s: float = Field(
        default=2.0, gt=0.0, le=600.0, description="learner/mocap link silent this long trips"
    )

    @field_validator("motor_temperature_max_c", mode="before")
    @classmethod
    def _temperature_off(cls, value: Any) -> Any:
        """TOML has no null: ``motor_temperature_max_c = "off"`` is how a file switches the check off."""
        return None if isinstance(value, str) and value.strip().lower() == "off" else value

    @model_validator(mode="after")
    def _boxes_ordered(self) -> SafetyConfig:
        for name in ("workspace_x_m", "workspace_y_m"):
            low, high = getattr(self, name)
            if low >= high:
                raise ValueError(f"safety.{name}: min ({low}) must be below max ({high})")
        return self


#: The emulator's default workspace on x and y (m): 12 m covers a 1 m/s gait for 10 s from the origin.
EMULATOR_WORKSPACE_M = (-12.0, 12.0)


class SafeStopConfig(_Section):
    """SafeStop: damp (kp = 0, kd > 0) for ``damping_s``, then disable and confirm from the replies."""

    damping_kd: float = Field(
        default=0.3, gt=0.0, le=5.0, description="damping gain, N·m·s/rad (must be > 0)"
    )
    damping_s: float = Field(default=1.0, ge=0.0, le=10.0, description="damping time before disabling, s")
    disable_attempts: int = Field(
        default=3, ge=1, le=20, description="disable tries until every motor confirms"
    )


class EmulatorSettings(_Section):
    """Only for mode = "emulator": how the in-process emulator runs."""

    clock: Literal["lockstep", "realtime"] = "lockstep"
    seed: int = Field(default=0, ge=0)
    gui: bool = False


class RobotConfig(BaseModel):
    """The whole robot. ``motors`` and ``imu`` are the drivers' models (raw tables until they are parsed)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(default="emulated-minitaur", min_length=1)
    mode: Literal["emulator", "hardware"] = "emulator"
    calibration: Path | None = Field(
        default=None, description="calibration TOML; None = the shipped emulated one"
    )
    buses: list[BusConfig] = Field(
        default_factory=lambda: [BusConfig()], description="[bus] (one bus) or [[buses]] (several)"
    )
    mocap: MocapConfig = MocapConfig()
    rates: RatesConfig = RatesConfig()
    gains: GainsConfig = GainsConfig()
    legs: LegConfig = LegConfig()
    reward: RewardConfig = RewardConfig()
    episode: EpisodeConfig = EpisodeConfig()
    safety: SafetyConfig = SafetyConfig()
    safestop: SafeStopConfig = SafeStopConfig()
    emulator: EmulatorSettings = EmulatorSettings()
    motors: list[MotorConfig] = Field(
        default_factory=default_motor_configs, description="[[motors]]: the 8 motors in leg-model order"
    )
    imu: ImuConfig = ImuConfig()

    @model_validator(mode="after")
    def _eight_unique_motors(self) -> RobotConfig:
        if len(self.motors) != 8:
            raise ValueError(
                f"motors: the leg model needs exactly 8 motors (allowed 8), got {len(self.motors)}"
            )
        try:
            check_unique_ids(self.motors, self.imu)
        except ValueError as err:
            raise ValueError(f"motors: {err}") from None
        return self

    @model_validator(mode="before")
    @classmethod
    def _emulator_workspace(cls, data: Any) -> Any:
        """The emulator's floor is 200 m wide: unless the file sets one, its workspace box is
        :data:`EMULATOR_WORKSPACE_M` on both axes, so a 1 m/s gait runs its whole 500-step episode (the
        hardware default, −1.5..4 m, would end any episode faster than 0.4 m/s early)."""
        if not isinstance(data, dict) or data.get("mode", "emulator") != "emulator":
            return data
        safety = data.get("safety", {})
        if not isinstance(safety, dict):
            return data  # a SafetyConfig object: the caller chose its workspace
        defaults = {"workspace_x_m": EMULATOR_WORKSPACE_M, "workspace_y_m": EMULATOR_WORKSPACE_M}
        return {**data, "safety": {**defaults, **safety}}

    @model_validator(mode="before")
    @classmethod
    def _one_bus_table(cls, data: Any) -> Any:
        """``[bus]`` is shorthand for a single entry of ``[[buses]]``."""
        if isinstance(data, dict) and "bus" in data:
            if "buses" in data:
                raise ValueError("bus: give either [bus] (one bus) or [[buses]] (several), not both")
            data = {**data, "buses": [data["bus"]]}
            del data["bus"]
        return data

    @model_validator(mode="after")
    def _buses_cover_the_motors(self) -> RobotConfig:
        names = [m.name for m in self.motors]
        if not self.buses:
            raise ValueError("buses: at least one bus is needed")
        if len({b.name for b in self.buses}) != len(self.buses):
            raise ValueError(f"buses: bus names must be unique, got {[b.name for b in self.buses]}")
        if sum(b.imu for b in self.buses) != 1:
            raise ValueError("buses: exactly one bus must carry the IMU (imu = true)")
        if len(self.buses) == 1:
            listed = self.buses[0].motors
            if listed and sorted(listed) != sorted(names):
                raise ValueError(f"buses.motors: a single bus carries all 8 motors {names}, got {listed}")
            return self
        claimed = [n for b in self.buses for n in b.motors]
        if sorted(claimed) != sorted(names):
            raise ValueError(
                f"buses.motors: with several buses every motor is listed on exactly one bus; "
                f"motors {names}, listed {claimed}"
            )
        if self.mode == "emulator":
            raise ValueError("buses: the emulator serves one bus; several buses need mode = 'hardware'")
        return self

    @property
    def bus(self) -> BusConfig:
        """The bus that carries the IMU (the only bus of a single-bus robot)."""
        return next(b for b in self.buses if b.imu)

    def bus_motors(self, bus: BusConfig) -> list[str]:
        """The motor names on ``bus``, in leg-model order."""
        names = [m.name for m in self.motors]
        return names if len(self.buses) == 1 else [n for n in names if n in bus.motors]

    @model_validator(mode="after")
    def _hardware_needs_real_devices(self) -> RobotConfig:
        if self.mode != "hardware":
            return self
        if self.calibration is None:
            raise ValueError("calibration: a hardware robot needs a calibration file (mode = 'hardware')")
        for bus in self.buses:
            if bus.spec.startswith("virtual:"):
                raise ValueError(
                    f"bus.spec: a hardware robot needs a real bus (socketcan:..., socketcand:...), "
                    f"bus {bus.name!r} is {bus.spec!r}"
                )
        if self.mocap.required and self.mocap.url is None:
            raise ValueError("mocap.url: a hardware robot needs a mocap URL (or mocap.required = false)")
        if self.safestop.damping_s <= 0.0:
            raise ValueError("safestop.damping_s: must be > 0 on hardware (allowed 0 < x <= 10)")
        return self

    @model_validator(mode="after")
    def _emulator_names_no_hardware(self) -> RobotConfig:
        """The emulator ignores bus specs and the mocap URL: a file that names real devices but runs the emulator
        (``mode`` left at its default) would silently train the built-in emulator instead of the robot."""
        if self.mode != "emulator":
            return self
        named = [
            f"bus {bus.name!r} spec {bus.spec!r}" for bus in self.buses if not bus.spec.startswith("virtual:")
        ]
        if self.mocap.url is not None:
            named.append(f"mocap.url {self.mocap.url!r}")
        if named:
            raise ValueError(
                f"mode: this file names real hardware ({'; '.join(named)}) but mode is 'emulator' (the default "
                "when mode is not set), which would run the built-in emulator and ignore them: set "
                'mode = "hardware" to run the robot, or remove bus.spec and mocap.url to use the emulator'
            )
        return self

    @model_validator(mode="after")
    def _temperature_watchdog_can_fire(self) -> RobotConfig:
        """A temperature mapping whose full scale (raw byte 255) stays at or below the limit would switch the
        over-temperature watchdog off as surely as NaN: refuse it."""
        limit = self.safety.motor_temperature_max_c
        if limit is None:
            return self
        for i, motor in enumerate(self.motors):
            if motor.reports_temperature and motor.temperature_full_scale_c <= limit:
                raise ValueError(
                    f"motors.{i}.temperature_scale: motor {motor.name} reads at most "
                    f"{motor.temperature_full_scale_c:.1f} °C (raw 255 × {motor.temperature_scale} + "
                    f"{motor.temperature_offset}), never above safety.motor_temperature_max_c = {limit} °C, so "
                    "the over-temperature watchdog could never trip: fix temperature_scale/temperature_offset"
                )
        return self

    @property
    def is_emulated(self) -> bool:
        return self.mode == "emulator"


def _range_text(metadata: list[Any]) -> str:
    """'0 < x <= 10' from a field's annotated-types constraints, '' when it has none."""
    low = high = ""
    for item in metadata:
        if isinstance(item, annotated_types.Gt):
            low = f"{item.gt} < "
        elif isinstance(item, annotated_types.Ge):
            low = f"{item.ge} <= "
        elif isinstance(item, annotated_types.Lt):
            high = f" < {item.lt}"
        elif isinstance(item, annotated_types.Le):
            high = f" <= {item.le}"
    return f"{low}x{high}" if (low or high) else ""


def _field_info(loc: tuple[int | str, ...]) -> tuple[str, str]:
    """The dotted field name and its allowed range for an error location inside RobotConfig."""
    model: type[BaseModel] | None = RobotConfig
    allowed = ""
    names: list[str] = []
    for part in loc:
        names.append(str(part))
        if isinstance(part, int) and model is not None:
            continue  # the index into a list of tables: its items are ``model``
        if model is None or not isinstance(part, str) or part not in model.model_fields:
            model = None
            continue
        info = model.model_fields[part]
        allowed = _range_text(list(info.metadata))
        annotation = info.annotation
        if get_origin(annotation) is list:  # [[motors]]: the next part is the index, then the item's fields
            (annotation,) = get_args(annotation)
        model = annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None
    return ".".join(names), allowed


def _problems(err: ValidationError) -> list[str]:
    lines: list[str] = []
    for item in err.errors(include_url=False):
        name, allowed = _field_info(tuple(item["loc"]))
        message = item["msg"].removeprefix("Value error, ")
        got = item.get("input")
        # Cross-field checks already start with the field's dotted name.
        line = f"{name}: {message}" if name and not message.startswith(name) else message
        if item["type"] not in {"value_error", "missing"} and not isinstance(got, dict):
            line += f" (got {got!r})"
        if allowed:
            line += f"; allowed range {allowed}"
        lines.append(line)
    return lines


def parse_robot_config(data: dict[str, Any], source: str = "<dict>") -> RobotConfig:
    """Validate a parsed robot table. :raises RobotConfigError: naming every bad field and its range."""
    try:
        return RobotConfig.model_validate(data)
    except ValidationError as err:
        raise RobotConfigError(source, _problems(err)) from None


def load_robot_config(path: str | Path | None) -> RobotConfig:
    """Load a robot TOML file; ``None`` is the built-in emulator (every default).

    A relative ``calibration`` path is resolved against the robot file's folder.

    :raises RobotConfigError: for an unreadable file, one not UTF-8, bad TOML, or a field outside its range.
    """
    if path is None:
        return RobotConfig()
    file = Path(path)
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except OSError as err:
        raise RobotConfigError(str(file), [f"cannot read the file: {err.strerror or err}"]) from None
    except UnicodeDecodeError as err:
        raise RobotConfigError(
            str(file), [f"not UTF-8 text (byte {err.start}: {err.reason}): save the file as UTF-8 TOML"]
        ) from None
    except tomllib.TOMLDecodeError as err:
        raise RobotConfigError(str(file), [f"not valid TOML: {err}"]) from None
    calibration = data.get("calibration")
    if isinstance(calibration, str) and not Path(calibration).is_absolute():
        data["calibration"] = str(file.parent / calibration)
    return parse_robot_config(data, str(file))


def config_hash(config: RobotConfig) -> str:
    """A stable short hash of the effective config, for records, logs and link handshakes."""
    return canonical_hash(config.model_dump(mode="json"))
