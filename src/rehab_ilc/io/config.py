"""Validated configuration: TOML in, frozen pydantic models out.

Precedence (lowest first): field defaults (the paper's values) < preset < config file <
``--set dotted.key=value`` overrides; ``--unset dotted.key`` puts a key back to its default.
Unknown keys are refused. Every error is one line that names the field (``controller.kp.0``),
the allowed range and the value given.
"""

from __future__ import annotations

import copy
import math
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from . import tomlfile

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

if TYPE_CHECKING:
    import numpy as np

    from ..models.arm import TwoLinkArm

PRESET_DIR = Path(__file__).resolve().parent.parent / "presets"

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
PosPair = Annotated[list[Pos], Field(min_length=2, max_length=2)]
NonNegPair = Annotated[list[NonNeg], Field(min_length=2, max_length=2)]
Pair = Annotated[list[Finite], Field(min_length=2, max_length=2)]


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field."""


def _check_joint_range(section: str, lo, hi) -> None:
    """``[section].joint_min`` below ``joint_max`` for each joint."""
    for j in range(2):
        if not lo[j] < hi[j]:
            raise ValueError(f"{section}.joint_min.{j}: must be below {section}.joint_max.{j} ({hi[j]}), got {lo[j]}")


# What the sensors' settings may be so that they do not hide a limit (Config's cross-check).
# A first-order low-pass at cut-off f_c passes a force at frequency f with the gain
# 1/sqrt(1 + (f/f_c)^2) and lags a ramp by its time constant 1/(2 pi f_c). At f_c >= 10 f the
# exercise's force reaches the law (whose yield acts on it before the limit) at 99.5 % of its
# amplitude, 5.7 degrees late; the floor keeps the time constant at most 16 ms whatever the
# exercise (a push or a spastic catch is faster than the exercise itself): a force rising at
# 100 N/s is read at most 1.6 N low. The limit checks read the sensor before this filter
# (Measurement.raw, core.plant.sense_raw); the bound keeps the law's view of the force honest.
SENSOR_CUTOFF_PER_EXERCISE_FREQUENCY = 10.0
SENSOR_CUTOFF_MIN_HZ = 10.0
# A quantised reading is up to half a quantum off the true value: a quantum of 2 % of the
# joint range (of the velocity limit) keeps that within 1 % of it.
QUANTUM_FRACTION = 0.02


def exercise_frequency(cfg) -> float:
    """The highest frequency (Hz) of what the exercise drives: the trajectory (the sinusoid's
    frequency; one move per duration for a minimum-jerk reach; the via points per duration for a
    periodic spline), and where their amplitude is not zero the target force, the patient's
    voluntary torque and the repeating disturbance.

    Parameters
    ----------
    cfg : Config
        The configuration (its ``trajectory``, ``impedance``, ``patient`` and ``disturbance``
        sections; the patient's voluntary torque counts only with ``patient.enabled``).

    Returns
    -------
    float
        The highest of those frequencies (Hz).
    """
    t = cfg.trajectory
    if t.kind == "paper_sinusoid":
        f = t.frequency
    elif t.kind == "periodic_spline":
        f = len(t.via_points or ()) / t.duration
    else:
        f = 1.0 / t.duration
    if any(a != 0 for a in cfg.impedance.f_d_amplitude):
        f = max(f, cfg.impedance.f_d_frequency)
    if cfg.patient.enabled and any(a != 0 for a in cfg.patient.voluntary_amplitude):
        f = max(f, cfg.patient.voluntary_frequency)
    if any(a != 0 for a in cfg.disturbance.repeating_amplitude):
        f = max(f, cfg.disturbance.repeating_frequency)
    return float(f)


def _check_sensors_show_limits(cfg) -> None:
    """Refuse a force filter slower than the exercise and the limit need, and angle or velocity
    quanta coarse against the joint range or the velocity limit (the bounds above), naming the
    key and the bound."""
    cutoff = cfg.contact.sensor_cutoff
    if cutoff:
        f_ex = exercise_frequency(cfg)
        bound = max(SENSOR_CUTOFF_MIN_HZ, SENSOR_CUTOFF_PER_EXERCISE_FREQUENCY * f_ex)
        if cutoff < bound:
            raise ValueError(
                f"contact.sensor_cutoff: must be 0 (the raw sensor) or at least {bound:g} Hz "
                f"(the larger of {SENSOR_CUTOFF_MIN_HZ:g} Hz and {SENSOR_CUTOFF_PER_EXERCISE_FREQUENCY:g} x the "
                f"exercise's highest frequency {f_ex:g} Hz: a slower filter hides how fast the contact force "
                f"rises), got {cutoff:g}"
            )
    s = cfg.safety
    span = min(s.joint_max[j] - s.joint_min[j] for j in range(2))
    bound = QUANTUM_FRACTION * span
    if cfg.noise.position_quantum > bound:
        raise ValueError(
            f"noise.position_quantum: must be at most {bound:.4g} rad ({QUANTUM_FRACTION:.0%} of the narrowest joint "
            f"range of safety.joint_min/joint_max, {span:g} rad), got {cfg.noise.position_quantum:g}"
        )
    bound = QUANTUM_FRACTION * s.max_velocity
    if cfg.noise.velocity_quantum > bound:
        raise ValueError(
            f"noise.velocity_quantum: must be at most {bound:.4g} rad/s ({QUANTUM_FRACTION:.0%} of "
            f"safety.max_velocity = {s.max_velocity:g} rad/s), got {cfg.noise.velocity_quantum:g}"
        )


# rad: what an exercise's angles (amplitude, offset, start, goal, via points) may be
MAX_EXERCISE_ANGLE = 1000.0
# what an entry of controller.gamma may be
MAX_GAMMA = 1e12
# the valves' dead time, in control periods, that a session (and its stability check) may model
MAX_DEAD_PERIODS = 1000


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ArmConfig(_Section):
    """``[arm]``: the 2-link arm (docs/decisions.md). SI units."""

    masses: PosPair = [1.0, 1.0]
    lengths: PosPair = [0.5, 0.5]
    com: NonNegPair = [0.25, 0.25]
    inertias: NonNegPair = [0.1, 0.1]
    gravity: NonNeg = 9.8


class TrajectoryConfig(_Section):
    """``[trajectory]``: the exercise. Angles in rad, times in s."""

    kind: Literal["paper_sinusoid", "minimum_jerk", "periodic_spline"] = "paper_sinusoid"
    duration: Pos = 1.0
    # paper_sinusoid: q_j = offset_j + amplitude_j sin(2 pi frequency t + phase_j)
    amplitude: Pair = [1.0, 1.0]
    frequency: Pos = 1.0
    phase: Pair = [0.0, math.pi / 2]
    offset: Pair = [0.0, 0.0]
    # minimum_jerk
    start: Pair = [0.0, 0.5]
    goal: Pair = [0.8, 1.2]
    # periodic_spline
    via_points: list[Pair] | None = None

    @model_validator(mode="after")
    def _check_kind(self):
        if self.kind == "periodic_spline" and (self.via_points is None or len(self.via_points) < 2):
            raise ValueError("trajectory.via_points: periodic_spline needs at least 2 via points [[q1, q2], ...]")
        for key in ("amplitude", "offset", "start", "goal"):
            # far past any joint's range; beyond, the exercise's velocity and acceleration overflow
            if any(abs(a) > MAX_EXERCISE_ANGLE for a in getattr(self, key)):
                raise ValueError(
                    f"trajectory.{key}: must be within +-{MAX_EXERCISE_ANGLE:g} rad, got {getattr(self, key)}"
                )
        if any(abs(a) > MAX_EXERCISE_ANGLE for p in self.via_points or () for a in p):
            raise ValueError(f"trajectory.via_points: must be within +-{MAX_EXERCISE_ANGLE:g} rad")
        return self


class ControllerConfig(_Section):
    """``[controller]``: the law and its gains (per-joint diagonals, SI units)."""

    kind: str = "ailc"  # a law of rehab_ilc.control.registry
    kp: PosPair = [8.0, 8.0]
    kd: PosPair = [8.0, 8.0]
    ki: NonNegPair = [0.0, 0.0]
    # adaptive ILC (eq. 5)
    gamma: Pos | list[Pos] | list[list[Finite]] = 15.0
    switching: Literal["sign", "sat"] = "sign"
    # rad/s, the boundary layer of sat(e'/eps): from far below any sensor's velocity resolution to
    # past any velocity the arm reaches (beyond it sat is linear everywhere)
    eps: Annotated[float, Field(ge=1e-6, le=100.0)] = 0.05
    regressor: Literal["paper", "gravity", "none"] = "paper"
    forgetting: Annotated[float, Field(ge=0, lt=1)] = 0.0
    # "in_trial": eq. 5 as printed (theta_k(t) from the error at t in the same trial);
    # "between_trials": the same update from trial k's logs after it, with a look-ahead
    theta_update: Literal["in_trial", "between_trials"] = "in_trial"
    learning_shift: Annotated[float, Field(ge=0.0, le=10.0)] = 0.0  # s, look-ahead of the between-trials update
    # where psi is evaluated: "measured" state (eq. 5 as printed) or the "reference" the loop tracks
    regressor_state: Literal["measured", "reference"] = "measured"
    projection: bool = False
    theta_bound: Pos | list[Pos] = 10.0
    # PID-type ILC
    l_p: NonNegPair = [20.0, 20.0]
    l_i: NonNegPair = [0.0, 0.0]
    l_d: NonNegPair = [5.0, 5.0]
    lookahead: bool = True
    # zero-phase Q-filter between trials (PID-ILC feedforward and AILC theta); None = off
    # Hz; from 0.01 Hz (far below any exercise's frequency: the filter's design stays well posed) to Nyquist
    q_filter_cutoff: Annotated[float, Field(ge=0.01, allow_inf_nan=False)] | None = None
    q_filter_order: Annotated[int, Field(ge=1, le=8)] = 2
    # the Q-filter's edges: "auto" is "periodic" for an exercise that ends as it starts (same
    # position and velocity: the trials then repeat one period of it) and "gust" otherwise
    q_filter_edges: Literal["auto", "gust", "odd", "periodic"] = "auto"

    @field_validator("kind")
    @classmethod
    def _registered(cls, v):
        from ..control.registry import LAWS

        if v not in LAWS:
            raise ValueError(f"one of {', '.join(LAWS)}, got {v!r}")
        return v

    @field_validator("gamma")
    @classmethod
    def _gamma_spd(cls, v):
        import numpy as np

        # far past any learning gain; beyond, phi Gamma phi^T and the reference theta overflow
        rows = v if isinstance(v, list) and v and isinstance(v[0], list) else [v if isinstance(v, list) else [v]]
        if any(abs(x) > MAX_GAMMA for row in rows for x in row):
            raise ValueError(f"entries must be at most {MAX_GAMMA:g} in magnitude")
        if isinstance(v, list) and v and isinstance(v[0], list):
            g = np.asarray(v, float)
            if g.ndim != 2 or g.shape[0] != g.shape[1]:
                raise ValueError(f"must be a square matrix, got shape {g.shape}")
            if not np.allclose(g, g.T):
                raise ValueError("must be symmetric")
            if np.linalg.eigvalsh(g)[0] <= 0:
                raise ValueError("must be positive definite (all eigenvalues > 0)")
        return v

    def gamma_matrix(self, m: int) -> np.ndarray:
        """Gamma as an (m, m) matrix from a scalar, a diagonal list or a full matrix.

        Parameters
        ----------
        m : int
            The number of parameters theta of the regressor phi (``controller.regressor``).

        Returns
        -------
        numpy.ndarray
            (m, m) learning gain Gamma: the scalar times the identity, the diagonal list on the
            diagonal, or the full matrix as given.

        Raises
        ------
        ConfigError
            A diagonal list does not have m entries, or the matrix is not (m, m).
        """
        import numpy as np

        g = self.gamma
        if isinstance(g, (int, float)):
            return float(g) * np.eye(m)
        if g and isinstance(g[0], list):
            mat = np.asarray(g, float)
        else:
            if len(g) != m:
                raise ConfigError(
                    f"controller.gamma: diagonal needs {m} entries for regressor {self.regressor!r}, got {len(g)}"
                )
            mat = np.diag(np.asarray(g, float))
        if mat.shape != (m, m):
            raise ConfigError(
                f"controller.gamma: needs shape ({m}, {m}) for regressor {self.regressor!r}, got {mat.shape}"
            )
        return mat

    def theta_bound_vector(self, m: int) -> np.ndarray:
        """The bound on each theta estimate as an (m,) array, from a scalar or a list of m entries.

        Parameters
        ----------
        m : int
            The number of parameters theta of the regressor phi (``controller.regressor``).

        Returns
        -------
        numpy.ndarray
            (m,) bound on each theta estimate (``controller.theta_bound``; a scalar is repeated).

        Raises
        ------
        ConfigError
            A list does not have m entries.
        """
        import numpy as np

        b = self.theta_bound
        if isinstance(b, (int, float)):
            return float(b) * np.ones(m)
        if len(b) != m:
            raise ConfigError(
                f"controller.theta_bound: needs 1 or {m} entries for regressor {self.regressor!r}, got {len(b)}"
            )
        return np.asarray(b, float)


class SimulationConfig(_Section):
    """``[simulation]``: the session. Times in s, angles in rad."""

    dt: Pos = 1e-4
    substeps: Annotated[int, Field(ge=1, le=1000)] = 1
    iterations: Annotated[int, Field(ge=1, le=100000)] = 5
    initial_error: Pair = [0.0, 0.0]
    initial_velocity_error: Pair = [0.0, 0.0]
    max_error: Pos = 1.0
    stability_check: Literal["error", "warn", "off"] = "error"
    # which trials keep their full time series: "all", "none", "ends" (first and last), or
    # every n-th (an integer, plus first and last); metrics are kept for every trial
    keep_trials: Literal["all", "none", "ends"] | Annotated[int, Field(ge=1)] = "all"
    # the memory a session's time series may take (bytes; rehab_ilc.simulation.memory): a
    # session that would need more is refused before it allocates. None: half of the RAM
    max_memory: Annotated[int, Field(ge=1)] | None = None


class NoiseConfig(_Section):
    """``[noise]``: sensor noise on the measured angles (rad) and velocities (rad/s), seeded."""

    position_std: NonNeg = 0.0
    position_quantum: NonNeg = 0.0
    velocity_std: NonNeg = 0.0
    velocity_quantum: NonNeg = 0.0
    seed: Annotated[int, Field(ge=0)] = 0


class ImuConfig(_Section):
    """``[imu]``: the joint angles and rates from an IMU on each link, fused by the x-io Fusion
    AHRS (``imufusion``), instead of encoders (models/imu.py). Off by default. SI units.

    The defaults are a consumer MEMS IMU's datasheet figures (a Bosch BMI088 class part:
    gyro noise 0.014 deg/s/sqrt(Hz), accelerometer 175 ug/sqrt(Hz)), a gyro offset calibrated
    at rest to within 0.1 deg/s, and Fusion's own gain and acceleration rejection.
    """

    enabled: bool = False
    sample_rate: Pos = 1000.0  # Hz; divides the control rate 1 / simulation.dt
    mount: PosPair = [0.25, 0.25]  # m, each unit's distance from its link's joint
    gyro_noise: NonNeg = 2.44e-4  # rad/s/sqrt(Hz), white, per axis
    gyro_bias: NonNeg = 1.75e-3  # rad/s, the turn-on offset left after calibration (std, per axis)
    gyro_bias_walk: NonNeg = 2e-5  # rad/s/sqrt(s), the offset's random walk
    accel_noise: NonNeg = 1.72e-3  # m/s^2/sqrt(Hz), white, per axis
    gain: Pos = 0.5  # Fusion's accelerometer feedback gain
    acceleration_rejection: NonNeg = 0.1745  # rad; Fusion ignores the accelerometer past this error (0: never)
    settle_time: Pos = 1.0  # s the units rest, fused, before a session's (or a reset trial's) first sample
    seed: Annotated[int, Field(ge=0)] = 0


# the [noise] keys of the encoders, which IMU angles replace
ENCODER_NOISE = ("position_std", "position_quantum", "velocity_std", "velocity_quantum")


def _check_imu(cfg) -> None:
    """Refuse an IMU setting that cannot be sampled or mounted, or encoder noise set beside
    IMU angles (the IMUs replace the encoders: their noise is ``[imu]``'s), naming the key."""
    imu = cfg.imu
    if not imu.enabled:
        return
    periods = 1.0 / (imu.sample_rate * cfg.simulation.dt)
    if periods < 1.0 - 1e-9 or abs(periods - round(periods)) > 1e-6 * periods:
        raise ValueError(
            f"imu.sample_rate: must divide the control rate 1 / simulation.dt = {1.0 / cfg.simulation.dt:g} Hz "
            f"(a sample every whole number of control periods), got {imu.sample_rate:g}"
        )
    for j in range(2):
        if imu.mount[j] > cfg.arm.lengths[j]:
            raise ValueError(
                f"imu.mount: unit {j + 1} must sit on its link, at most arm.lengths[{j}] = "
                f"{cfg.arm.lengths[j]:g} m from its joint, got {imu.mount[j]:g}"
            )
    for key in ENCODER_NOISE:
        if getattr(cfg.noise, key):
            raise ValueError(
                f"noise.{key}: must be 0 with imu.enabled = true (the IMUs replace the encoders; "
                f"their noise is set in [imu]), got {getattr(cfg.noise, key):g}"
            )


class DisturbanceConfig(_Section):
    """``[disturbance]``: tau_d of eq. 1 (N m), held per control period.

    Repeating: ``offset + amplitude sin(2 pi frequency t + phase)``, the same every trial.
    Non-repeating: Gaussian, new every trial (seeded by ``noise.seed``), optionally
    low-passed by a first-order filter of ``nonrepeating_cutoff`` Hz.
    """

    repeating_amplitude: Pair = [0.0, 0.0]
    repeating_frequency: NonNeg = 1.0
    repeating_phase: Pair = [0.0, 0.0]
    repeating_offset: Pair = [0.0, 0.0]
    nonrepeating_std: NonNegPair = [0.0, 0.0]
    nonrepeating_cutoff: Pos | None = None


class PatientConfig(_Section):
    """``[patient]``: the impaired limb held through the cuff (models/patient.py). Off by default.

    The limb shares the robot's link lengths (it lies along the robot); its segment inertia
    is its own. ``gravity = 0`` means the limb's weight is carried by a sling, as in most
    upper-limb devices.
    """

    enabled: bool = False
    masses: PosPair = [0.6, 0.4]  # kg, what of the limb the cuff carries
    com: NonNegPair = [0.2, 0.2]
    inertias: NonNegPair = [0.005, 0.004]
    gravity: NonNeg = 0.0
    stiffness: NonNegPair = [5.0, 4.0]
    damping: NonNegPair | None = None  # default 0.05 x stiffness
    rest_posture: Pair = [0.0, 0.5]
    spasticity_gain: NonNeg = 0.0
    spasticity_threshold: NonNeg = 3.0
    voluntary_amplitude: Pair = [0.0, 0.0]
    voluntary_frequency: NonNeg = 1.0
    voluntary_phase: Pair = [0.0, 0.0]
    pulse_start: NonNeg = 0.0
    pulse_duration: NonNeg = 0.0
    pulse_torque: Pair = [0.0, 0.0]
    variation: Literal["none", "drift", "jump"] = "none"
    variation_fraction: Annotated[float, Field(ge=0, lt=1)] = 0.0


class ContactConfig(_Section):
    """``[contact]``: the cuff (spring-damper), the upper-arm strap and the force sensor."""

    stiffness: Pos = 2000.0  # N/m
    damping: NonNeg = 20.0  # N s/m
    strap_stiffness: NonNeg = 200.0  # N m/rad, upper arm on link 1
    strap_damping: NonNeg = 2.0  # N m s/rad
    sensor_std: NonNeg = 0.0  # N, per axis
    sensor_offset: Pair = [0.0, 0.0]  # N
    sensor_cutoff: NonNeg = 100.0  # Hz, first-order low-pass; 0 = raw (no filter)

    @field_validator("sensor_cutoff", mode="before")
    @classmethod
    def _raw_sensor(cls, v):
        return 0.0 if v is None else v  # None (from Python) is the raw sensor too: written as 0


class ActuatorConfig(_Section):
    """``[actuator]``: ``ideal`` torque, or pneumatic muscles (eq. 3) through valves."""

    kind: Literal["ideal", "pam"] = "ideal"
    muscle: Literal["linear", "tondu_lopez"] = "linear"
    moment_arm: PosPair = [0.58, 0.58]  # m
    muscles_per_side: Annotated[list[Annotated[int, Field(ge=1, le=8)]], Field(min_length=2, max_length=2)] = [2, 1]
    contraction: Annotated[float, Field(gt=0, lt=1)] = 0.08  # zeta at the fit point of eq. 3
    contraction_per_rad: NonNeg = 0.1  # Tondu-Lopez: d(eps)/dq
    mid_posture: Pair = [0.0, 0.0]  # rad, where both muscles of a joint have zeta0
    max_contraction: Annotated[float, Field(gt=0, lt=1)] = 0.25
    max_pressure: Pos = 6.0  # bar
    lag: Annotated[float, Field(ge=1e-6, le=10.0)] = 0.09  # s, first-order pressure lag
    dead_time: Annotated[float, Field(ge=0.0, le=1.0)] = 0.03  # s (and at most MAX_DEAD_PERIODS control periods)
    antagonist: Literal["vent", "precharge"] = "vent"  # inactive muscles: 0 bar, or their zero-force pressure
    lag_compensation: bool = True  # invert the lag with a lead-lag on the command
    compensation_filter: Annotated[float, Field(ge=1e-6, le=10.0)] = 0.01  # s, T_f of the lead-lag


class ImpedanceConfig(_Section):
    """``[impedance]``: the target impedance of eq. 4 (joint space) and F_d(t) (task space, N)."""

    m_d: PosPair = [0.1, 0.1]  # kg m^2
    c_d: NonNegPair = [20.0, 20.0]  # N m s/rad
    s_d: NonNegPair = [100.0, 100.0]  # N m/rad
    f_d_offset: Pair = [0.0, 0.0]
    f_d_amplitude: Pair = [0.0, 0.0]
    f_d_frequency: NonNeg = 1.0
    f_d_phase: Pair = [0.0, 0.0]
    force_feedforward: bool = True


class CalibrationConfig(_Section):
    """``[calibration]``: the position loop of a therapy protocol's calibration phases (the force
    sensor's zeroing, the range-of-motion moves, the stretch test): a PID law on this arm, its
    integral taking up the arm's weight, its gains checked by the sampled-loop stability check
    before a session starts."""

    # for a torque-driven arm: the integral takes up the arm's weight (10 N m and more at the
    # shoulder, which would make a PD loop of these gains sag 0.12 rad) within a few tenths of a
    # second; stiff against a limb of up to about 20 N m/rad, well damped at a 1 ms period
    kp: PosPair = [80.0, 80.0]  # N m/rad
    ki: NonNegPair = [400.0, 400.0]  # N m/(rad s)
    kd: NonNegPair = [12.0, 12.0]  # N m s/rad


class _MotionLimits(_Section):
    """What ``[safety]`` and ``[rig]`` both limit, each on its own side of the link: the joints'
    range ``joint_min`` < ``joint_max`` (rad, per joint), their speed ``max_velocity`` (rad/s) and
    the contact force's magnitude ``max_contact_force`` (N). The controller's supervisor stops
    at ``[safety]``'s; the rig vents at its own ``[rig]`` ones, and at a session's ``[safety]``
    ones widened by its margins."""

    section: ClassVar[str]
    joint_min: Pair
    joint_max: Pair
    max_velocity: Pos
    max_contact_force: Pos

    @model_validator(mode="after")
    def _check_limits(self):
        _check_joint_range(self.section, self.joint_min, self.joint_max)
        return self


class SafetyConfig(_MotionLimits):
    """``[safety]``: the contact-force limit (N) and how the controller yields before it; the
    limits the real-time supervisor checks every cycle (rad, rad/s, bar), independent of the law."""

    section: ClassVar[str] = "safety"
    max_contact_force: Pos = 40.0
    yield_fraction: Annotated[float, Field(gt=0, lt=1)] = 0.9  # yield from this fraction of the limit
    yield_scale: Annotated[float, Field(gt=0, le=1)] = 0.05
    joint_min: Pair = [-2.5, -2.5]
    joint_max: Pair = [2.5, 2.5]
    max_velocity: Pos = 12.0
    max_pressure: Pos = 6.5
    # the protective stop on the contact force: hold the posture, or vent every muscle
    force_stop: Literal["hold", "vent"] = "hold"
    # N: while a stop holds the posture, a contact force above max_contact_force plus this vents
    # (a patient pushing against the held arm must not push the force on past the limit)
    hold_force_margin: Annotated[float, Field(ge=0.0, le=50.0)] = 5.0
    # lost or stale sensor data for this many cycles in a row: stop
    stale_cycles: Annotated[int, Field(ge=1, le=1000)] = 20
    # the real-time loop fell this many samples behind the device in one late cycle: stop
    # (vent), since the law would act on a reference that jumped ahead of the arm
    max_skipped_samples: Annotated[int, Field(ge=0, le=100000)] = 20
    # s: the link's round trip (a command to the device until the sample that echoes it is read;
    # one to two control periods on loopback) above this on 10 new samples in a row: stop (vent)
    max_round_trip: Annotated[float, Field(ge=0.002, le=10.0)] = 0.02


class RealtimeConfig(_Section):
    """``[realtime]``: the real-time loop against a device (``rehab-ilc rig``). Times in s.

    The control period is ``simulation.dt`` (1 ms by default, 2-5 ms allowed)."""

    rest: NonNeg = 1.0  # between trials, the arm held at the start posture; learning runs then
    # the last part of the rest: a run-up from the start posture at rest into the trial's initial
    # velocity and acceleration (a trial that starts moving, like the paper's sinusoid, then starts
    # as in the simulation); 0: trials start from rest
    run_up: NonNeg = 0.6
    # the first part of the rest: a run-down from the state a trial ended in (the paper's
    # exercise ends moving) to the start posture at rest; 0: the hold stops the arm at once
    run_down: NonNeg = 0.3
    home_time: Pos = 2.0  # staged start: from the measured posture to the start posture
    # the hold law of rest, homing and run-up (hold_period): inverse-dynamics feedforward plus PID
    hold_kp: PosPair = [300.0, 300.0]  # N m/rad
    hold_kd: NonNegPair = [25.0, 25.0]  # N m s/rad
    hold_ki: NonNegPair = [200.0, 200.0]  # N m/(rad s)
    # with a patient, the hold law also cancels the measured cuff load (tau -= J^T F_m), so the
    # limb's weight, stiffness and resistance do not drag the run-up off the trial's initial
    # state; never during a protective stop's hold (a force spike would come back as torque)
    hold_force_compensation: bool = True
    # a cycle past its deadline: "device" skips the trial samples the device took meanwhile
    # (its sample counter), not those of a pause it did not live either, and waits (the last
    # command again) while the device has no new sample; "skip" skips by the wall clock; "run"
    # runs the missed samples late (rehab_ilc.realtime.loop)
    late_policy: Literal["device", "skip", "run"] = "device"
    # a trial with more samples than this whose cycles ran late (over half a period) or were
    # skipped is recorded but not learned from: it was not the repetition the others were.
    # None: learn from every trial (the default: on a machine that pauses, as the one this was
    # measured on, nearly every trial has some and learning from none is worse)
    max_late_samples: Annotated[int, Field(ge=0)] | None = None
    # the samples of a trial from a late or skipped one to this long after it (s) are not
    # learned from: there the next trial keeps the previous one's u_ff / theta. None: learn
    # from every sample
    late_settle: Annotated[float, Field(ge=0, le=1.0)] | None = None
    watchdog: Annotated[float, Field(ge=0.002, le=1.0)] = 0.02  # the rig vents after this long without commands
    spin: Annotated[float, Field(ge=0, le=0.005)] = 0.0003  # busy-wait this long before each deadline
    # the loop's scheduling: 0 the normal scheduler; 1-99 SCHED_FIFO at that priority, so that no
    # normal process (another user's included) can make its cycles late (needs root or
    # CAP_SYS_NICE; rehab_ilc.realtime.clock.realtime_priority). The rig's serve loop reads its
    # own config's value
    priority: Annotated[int, Field(ge=0, le=99)] = 0
    seed: Annotated[int, Field(ge=0)] = 0  # the rig's sensor noise
    # before the session: this long of the deadline wait with nothing to do, to tell whether
    # the machine can hold the period at all (reported; the CLI warns). 0: skip
    preflight: Annotated[float, Field(ge=0, le=60)] = 1.0
    # Lab Streaming Layer outlets of the state and force streams (needs pylsl: the "lsl" extra)
    lsl: bool = False
    lsl_name: Annotated[str, Field(min_length=1, max_length=64)] = "rehab_ilc"  # streams <name>_state, <name>_force

    @model_validator(mode="after")
    def _check_run_up(self):
        if self.run_up > self.rest:
            raise ValueError(f"realtime.run_up: must not exceed realtime.rest = {self.rest:g} s, got {self.run_up:g}")
        if self.run_down + self.run_up > self.rest + 1e-12:
            raise ValueError(
                f"realtime.run_down: run_down + run_up must not exceed realtime.rest = {self.rest:g} s, "
                f"so at most {self.rest - self.run_up:g} s, got {self.run_down:g}"
            )
        return self


class RigConfig(_MotionLimits):
    """``[rig]``: the limits the rig server enforces on its own side, whatever its controller
    commands and independent of the controller's supervisor (defence in depth). SI units, bar.

    Commands beyond ``max_torque`` (N m per joint) or ``max_pressure`` (bar; default
    ``actuator.max_pressure``) are clamped to them (``on_excess = "clamp"``, counted) or vent
    and latch the rig (``"vent"``). Measured angles outside ``[joint_min, joint_max]`` (rad),
    velocities above ``max_velocity`` (rad/s) or a non-finite reading vent and latch it until a
    reset, and so does a measured contact force above ``max_contact_force`` (N, its magnitude).
    While a session holds it, the rig also enforces that session's own joint, velocity and
    force limits (its controller's ``safety.joint_min``, ``joint_max``, ``max_velocity``,
    ``max_contact_force``, sent in the handshake: for therapy, the therapist's) widened by
    ``limit_margin`` rad, ``velocity_margin`` rad/s and ``force_margin`` N, where they are
    narrower than its own: a stalled or faulty controller cannot take the arm past them. A
    session whose controller sent nothing valid for ``session_timeout`` s ends: the rig is
    free for another controller (its watchdog vented long before)."""

    section: ClassVar[str] = "rig"
    max_torque: PosPair = [100.0, 100.0]
    max_pressure: Pos | None = None
    on_excess: Literal["clamp", "vent"] = "clamp"
    joint_min: Pair = [-3.0, -3.0]
    joint_max: Pair = [3.0, 3.0]
    max_velocity: Pos = 20.0
    max_contact_force: Pos = 150.0
    # beyond the session's own limits (where its supervisor stops first), before the rig vents
    limit_margin: Annotated[float, Field(ge=0.0, le=1.0)] = 0.1
    velocity_margin: Annotated[float, Field(ge=0.0, le=20.0)] = 2.0
    force_margin: Annotated[float, Field(ge=0.0, le=100.0)] = 5.0
    session_timeout: Annotated[float, Field(ge=0.05, le=60.0)] = 2.0


# ---------------------------------------------------------------- [device.daq]: an NI card's channel map

# the NI PCI-6289 of the paper's rig: 32 single-ended analog inputs and 4 analog outputs, +-10 V
DAQ_AI_CHANNELS = 32
DAQ_AO_CHANNELS = 4
DAQ_VOLTS = 10.0
_PHYSICAL = re.compile(r"^(?P<dev>[A-Za-z][A-Za-z0-9_]*)/(?P<kind>ai|ao)(?P<n>[0-9]{1,2})$")
Volts = Annotated[float, Field(ge=-DAQ_VOLTS, le=DAQ_VOLTS, allow_inf_nan=False)]
VoltRange = Annotated[list[Volts], Field(min_length=2, max_length=2)]


class _DaqGroup(_Section):
    """Channels of one quantity: their physical names, and the volts each may take."""

    channels: list[str]
    range: VoltRange

    @model_validator(mode="after")
    def _range_rises(self):
        if not self.range[0] < self.range[1]:
            raise ValueError(f"range: [{self.range[0]}, {self.range[1]}] V must rise (min < max)")
        return self


class DaqValves(_DaqGroup):
    """``[device.daq.valves]``: the valves' analog outputs, V = offset + bar / bar_per_volt.

    The proportional valves' analog outputs, one per muscle group in
    the model's order (joint 1 flexor, joint 1 extensor, joint 2 flexor, joint 2 extensor):
    volts = ``offset`` + pressure / ``bar_per_volt``; ``vent`` (V) is what vents a valve (the
    watchdog's expiration state)."""

    channels: Annotated[list[str], Field(min_length=4, max_length=4)] = ["Dev1/ao0", "Dev1/ao1", "Dev1/ao2", "Dev1/ao3"]
    bar_per_volt: Pos = 0.6
    offset: Volts = 0.0
    vent: Volts = 0.0
    range: VoltRange = [0.0, 10.0]


class DaqPressures(_DaqGroup):
    """``[device.daq.pressure]``: the pressure sensors' inputs, bar = (V - offset) x bar_per_volt.

    The pressure sensors' analog inputs, in the valves' order:
    pressure = (volts - ``offset``) x ``bar_per_volt``."""

    channels: Annotated[list[str], Field(min_length=4, max_length=4)] = ["Dev1/ai0", "Dev1/ai1", "Dev1/ai2", "Dev1/ai3"]
    bar_per_volt: Pos = 1.0
    offset: Volts = 0.0
    range: VoltRange = [-0.5, 10.0]


class DaqForce(_DaqGroup):
    """``[device.daq.force]``: the force sensor's inputs, N = calibration (2 x 3) x (V - offset).

    The force sensor's analog inputs, one per axis (3): the contact
    force in the base frame, x and y (N) = ``calibration`` (2 x 3, N/V) times (volts -
    ``offset``)."""

    channels: Annotated[list[str], Field(min_length=3, max_length=3)] = ["Dev1/ai4", "Dev1/ai5", "Dev1/ai6"]
    calibration: Annotated[
        list[Annotated[list[Finite], Field(min_length=3, max_length=3)]], Field(min_length=2, max_length=2)
    ] = [
        [20.0, 0.0, 0.0],
        [0.0, 20.0, 0.0],
    ]
    offset: Annotated[list[Volts], Field(min_length=3, max_length=3)] = [0.0, 0.0, 0.0]
    range: VoltRange = [-10.0, 10.0]


class _DaqJoints(_DaqGroup):
    """A joint sensor's analog inputs, one per joint: value = (volts - ``offset``) x
    ``per_volt``, in the model's joint convention (a sensor mounted the other way round has a
    negative ``per_volt``)."""

    channels: Annotated[list[str], Field(min_length=2, max_length=2)]
    per_volt: Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=2, max_length=2)]
    offset: Annotated[list[Volts], Field(min_length=2, max_length=2)] = [0.0, 0.0]
    range: VoltRange = [-10.0, 10.0]

    @model_validator(mode="after")
    def _gains(self):
        for j, g in enumerate(self.per_volt):
            if g == 0.0:
                raise ValueError(f"per_volt[{j}]: 0 reads every value as the same (a non-zero gain per joint)")
        return self


class DaqAngles(_DaqJoints):
    """``[device.daq.angles]``: the joints' angle sensors, rad = (V - offset) x per_volt.

    The joints' angle sensors (an IMU's or a potentiometer's
    output), rad = (volts - ``offset``) x ``per_volt`` (rad/V)."""

    channels: Annotated[list[str], Field(min_length=2, max_length=2)] = ["Dev1/ai8", "Dev1/ai9"]
    per_volt: Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=2, max_length=2)] = [
        0.5,
        0.5,
    ]


class DaqVelocities(_DaqJoints):
    """``[device.daq.velocities]``: the joints' rate sensors, rad/s = (V - offset) x per_volt.

    The joints' rate sensors (a gyro's or a tachometer's
    output), rad/s = (volts - ``offset``) x ``per_volt`` (rad/s per V)."""

    channels: Annotated[list[str], Field(min_length=2, max_length=2)] = ["Dev1/ai10", "Dev1/ai11"]
    per_volt: Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=2, max_length=2)] = [
        2.5,
        2.5,
    ]


class DaqConfig(_Section):
    """``[device.daq]``: the NI-DAQmx card the arm is wired to, its watchdog and its channels.

    The NI-DAQmx card the arm is wired to, for the NI-DAQmx backend and its
    twin (``rehab-ilc rig serve --as daq``): its name, its watchdog and every channel with its
    scaling and range (volts).

    Validated before anything is energised: every channel is a physical channel of the card
    (``DEVICE/aiN``, N < 32, for inputs; ``DEVICE/aoN``, N < 4, for outputs), none is used
    twice, and each range holds what the session's limits need, so that a limit is never
    hidden by an input saturating (``safety.joint_min``/``joint_max`` within the angles' range,
    ``safety.max_velocity`` within the velocities', ``actuator.max_pressure`` within the
    pressures' and the valves', ``safety.max_contact_force`` within the force's)."""

    section: ClassVar[str] = "device.daq"
    device: Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9_]*$")] = "Dev1"
    watchdog: Annotated[float, Field(ge=0.005, le=10.0)] = 0.05  # s, the card vents the valves after it
    valves: DaqValves = DaqValves()
    pressure: DaqPressures = DaqPressures()
    force: DaqForce = DaqForce()
    angles: DaqAngles = DaqAngles()
    velocities: DaqVelocities = DaqVelocities()

    def groups(self) -> dict[str, _DaqGroup]:
        """The channel groups by their key (``valves``, ``pressure``, ``force``, ``angles``,
        ``velocities``).

        Returns
        -------
        dict of str to group
            Each group of channels.
        """
        return {
            "valves": self.valves,
            "pressure": self.pressure,
            "force": self.force,
            "angles": self.angles,
            "velocities": self.velocities,
        }

    @model_validator(mode="after")
    def _channels(self):
        seen: dict[str, str] = {}
        for key, group in self.groups().items():
            kind = "ao" if key == "valves" else "ai"
            top = DAQ_AO_CHANNELS if kind == "ao" else DAQ_AI_CHANNELS
            for i, name in enumerate(group.channels):
                where = f"{key}.channels[{i}]"
                m = _PHYSICAL.match(name)
                if m is None or m["dev"] != self.device or m["kind"] != kind or int(m["n"]) >= top:
                    raise ValueError(
                        f"device.daq.{where}: {name!r} is not one of the card's {self.device}/{kind}0..{kind}{top - 1}"
                    )
                if name in seen:
                    raise ValueError(f"device.daq.{where}: {name!r} is also device.daq.{seen[name]}")
                seen[name] = where
        lo, hi = self.valves.range
        if not lo <= self.valves.vent <= hi:
            raise ValueError(f"device.daq.valves.vent: {self.valves.vent} V is outside valves.range [{lo}, {hi}] V")
        return self


def _check_daq_ranges(cfg) -> None:
    """Each input's range holds what the session's limits need, and the valves' what the
    muscles need: a limit never hidden by a saturated input, a set-point never out of reach."""
    d = cfg.device.daq
    if d is None:
        return
    s, a = cfg.safety, cfg.actuator

    def span(g, j, per_volt):
        lo, hi = sorted(((g.range[0] - g.offset[j]) * per_volt, (g.range[1] - g.offset[j]) * per_volt))
        return lo, hi

    for j in range(2):
        lo, hi = span(d.angles, j, d.angles.per_volt[j])
        if not (lo < s.joint_min[j] and s.joint_max[j] < hi):
            raise ValueError(
                f"device.daq.angles.range: joint {j + 1} reads {lo:.4g} to {hi:.4g} rad, which must hold "
                f"safety.joint_min..joint_max ({s.joint_min[j]:.4g} to {s.joint_max[j]:.4g} rad) with room beyond"
            )
        lo, hi = span(d.velocities, j, d.velocities.per_volt[j])
        if not (lo < -s.max_velocity and s.max_velocity < hi):
            raise ValueError(
                f"device.daq.velocities.range: joint {j + 1} reads {lo:.4g} to {hi:.4g} rad/s, which must hold "
                f"+-safety.max_velocity ({s.max_velocity:.4g} rad/s) with room beyond"
            )
    p = d.pressure
    top = (p.range[1] - p.offset) * p.bar_per_volt
    bottom = (p.range[0] - p.offset) * p.bar_per_volt
    if not (bottom < 0.0 and a.max_pressure < top):
        raise ValueError(
            f"device.daq.pressure.range: reads {bottom:.4g} to {top:.4g} bar, which must hold 0 to "
            f"actuator.max_pressure ({a.max_pressure:.4g} bar) with room on both sides"
        )
    v = d.valves
    if not (v.range[0] <= v.offset and v.offset + a.max_pressure / v.bar_per_volt <= v.range[1]):
        raise ValueError(
            f"device.daq.valves.range: [{v.range[0]}, {v.range[1]}] V must hold the set-points 0 to "
            f"actuator.max_pressure ({a.max_pressure:.4g} bar), {v.offset:.4g} to "
            f"{v.offset + a.max_pressure / v.bar_per_volt:.4g} V"
        )
    f = d.force
    import numpy as np

    calib = np.asarray(f.calibration, dtype=float)
    if np.linalg.matrix_rank(calib) < 2:
        raise ValueError("device.daq.force.calibration: rank below 2, it cannot tell the force's x from its y")
    inverse = np.linalg.pinv(calib)
    for axis, name in ((0, "x"), (1, "y")):
        for sign in (1.0, -1.0):
            force = np.zeros(2)
            force[axis] = sign * s.max_contact_force
            volts = inverse @ force + np.asarray(f.offset)
            if not np.all((f.range[0] < volts) & (volts < f.range[1])):
                raise ValueError(
                    f"device.daq.force.range: a force of {sign * s.max_contact_force:+.4g} N in {name} "
                    f"(safety.max_contact_force) reads {np.round(volts, 3).tolist()} V, beyond "
                    f"[{f.range[0]}, {f.range[1]}] V"
                )


NodeId = Annotated[int, Field(ge=1, le=127)]


class CanopenConfig(_Section):
    """``[device.canopen]``: the joints' CiA 402 drives on a CAN bus, for the CANopen backend.

    The two joints' drives (CiA 402, cyclic synchronous torque), their node ids and the
    scaling of their objects, and the heartbeats that guard the session: every node produces
    one every ``heartbeat`` s; a drive that hears no heartbeat of the controller (node
    ``master``) for ``heartbeat_timeout`` s quick-stops, and a drive silent for as long stops
    the session. Positions (0x6064) are in encoder counts, velocities (0x606C) in the drive's
    units, torques (0x6071, 0x6077) in thousandths of the rated torque (0x6076)."""

    section: ClassVar[str] = "device.canopen"
    nodes: Annotated[list[NodeId], Field(min_length=2, max_length=2)] = [1, 2]
    master: NodeId = 127  # the controller's node id: its heartbeat's COB-ID is 0x700 + master
    counts_per_rad: PosPair = [651.8986469044033, 651.8986469044033]  # 4096 counts a turn
    velocity_per_rad_s: PosPair = [1000.0, 1000.0]  # 0x606C units per rad/s (mrad/s)
    rated_torque: PosPair = [20.0, 20.0]  # N m: 0x6076, the unit of 0x6071 is its thousandth
    heartbeat: Annotated[float, Field(ge=0.005, le=1.0)] = 0.02  # s, every node's producer time
    heartbeat_timeout: Annotated[float, Field(ge=0.01, le=5.0)] = 0.2  # s

    @model_validator(mode="after")
    def _distinct(self):
        if self.nodes[0] == self.nodes[1] or self.master in self.nodes:
            raise ValueError(
                f"device.canopen.nodes: two drives and the controller need three node ids, got nodes "
                f"{self.nodes} and master {self.master}"
            )
        if self.heartbeat_timeout < 2 * self.heartbeat:
            raise ValueError(
                f"device.canopen.heartbeat_timeout: at least two heartbeats (2 x device.canopen.heartbeat = "
                f"{2 * self.heartbeat:g} s), got {self.heartbeat_timeout:g}"
            )
        return self


class DeviceConfig(_Section):
    """``[device]``: the hardware behind a real-time session's arm, beside the project's UDP rig.

    The hardware the arm of a real-time session is behind, where the rig is
    not the project's own UDP rig: ``[device.daq]``, an NI-DAQmx card's channel map;
    ``[device.canopen]``, the joints' CANopen drives."""

    section: ClassVar[str] = "device"
    daq: DaqConfig | None = None
    canopen: CanopenConfig | None = None


class Config(_Section):
    """A whole scenario."""

    preset: str | None = None
    arm: ArmConfig = ArmConfig()
    trajectory: TrajectoryConfig = TrajectoryConfig()
    controller: ControllerConfig = ControllerConfig()
    simulation: SimulationConfig = SimulationConfig()
    noise: NoiseConfig = NoiseConfig()
    imu: ImuConfig = ImuConfig()
    disturbance: DisturbanceConfig = DisturbanceConfig()
    patient: PatientConfig = PatientConfig()
    contact: ContactConfig = ContactConfig()
    actuator: ActuatorConfig = ActuatorConfig()
    impedance: ImpedanceConfig = ImpedanceConfig()
    safety: SafetyConfig = SafetyConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    realtime: RealtimeConfig = RealtimeConfig()
    rig: RigConfig = RigConfig()
    device: DeviceConfig = DeviceConfig()

    @model_validator(mode="after")
    def _cross_checks(self):
        from ..control.laws import n_theta
        from ..models.arm import TwoLinkArm

        TwoLinkArm(
            masses=self.arm.masses,
            lengths=self.arm.lengths,
            com=self.arm.com,
            inertias=self.arm.inertias,
            gravity=self.arm.gravity,
        )
        p = self.patient  # the limb is a 2-link arm too, along the robot's links (its model is built even when off)
        try:
            TwoLinkArm(masses=p.masses, lengths=self.arm.lengths, com=p.com, inertias=p.inertias, gravity=0.0)
        except ValueError as err:
            raise ValueError(str(err).replace("arm.", "patient.", 1).replace("the arm's", "the limb's")) from None
        m = n_theta(self.controller.regressor)
        self.controller.gamma_matrix(m)
        self.controller.theta_bound_vector(m)
        if self.controller.q_filter_cutoff is not None and self.controller.q_filter_cutoff >= 0.5 / self.simulation.dt:
            raise ValueError(
                f"controller.q_filter_cutoff: must be below the Nyquist frequency {0.5 / self.simulation.dt:g} Hz, "
                f"got {self.controller.q_filter_cutoff}"
            )
        from ..control.registry import get as get_law

        if get_law(self.controller.kind).needs_patient and not self.patient.enabled:
            raise ValueError(
                f'controller.kind: "{self.controller.kind}" acts on the contact force and needs patient.enabled = true'
            )
        periods = self.trajectory.duration / self.simulation.dt
        if not math.isfinite(periods):
            raise ValueError(
                f"simulation.dt: must leave a finite number of control periods in trajectory.duration "
                f"= {self.trajectory.duration:g} s, got {self.simulation.dt:g} s"
            )
        if round(periods) < 2:
            raise ValueError("trajectory.duration: must span at least 2 control periods of simulation.dt")
        if self.safety.max_round_trip < 3 * self.simulation.dt:
            # the round trip read once per cycle is one to two periods on any link
            raise ValueError(
                f"safety.max_round_trip: must be at least 3 control periods (3 x simulation.dt = "
                f"{3 * self.simulation.dt:g} s), got {self.safety.max_round_trip:g}"
            )
        _check_sensors_show_limits(self)
        _check_imu(self)
        _check_daq_ranges(self)
        a = self.actuator
        if a.kind == "pam" and a.dead_time > MAX_DEAD_PERIODS * self.simulation.dt:
            # the dead time is a delay line of that many periods, in the loop and in its stability check
            raise ValueError(
                f"actuator.dead_time: must be at most {MAX_DEAD_PERIODS} control periods "
                f"({MAX_DEAD_PERIODS} x simulation.dt = {MAX_DEAD_PERIODS * self.simulation.dt:g} s), "
                f"got {a.dead_time:g}"
            )
        return self

    def arm_model(self) -> TwoLinkArm:
        """The robot arm of ``[arm]`` as a :class:`~rehab_ilc.models.arm.TwoLinkArm` (SI units).

        Returns
        -------
        TwoLinkArm
            The arm with ``[arm]``'s masses (kg), lengths (m), centres of mass (m), inertias
            (kg m^2) and gravity (m/s^2).
        """
        from ..models.arm import TwoLinkArm

        a = self.arm
        return TwoLinkArm(masses=a.masses, lengths=a.lengths, com=a.com, inertias=a.inertias, gravity=a.gravity)

    def to_dict(self) -> dict:
        """The configuration as plain data (what ``config.toml`` holds; None for optional keys unset).

        Returns
        -------
        dict
            One dict per section, of JSON-compatible values.
        """
        return self.model_dump(mode="json")

    def replace(self, **changes: Any) -> Config:
        """A new, validated configuration with ``changes`` applied, by dotted key.

        Parameters
        ----------
        **changes : Any
            Values by dotted key: ``cfg.replace(**{"simulation.dt": 1e-3, "controller.kp": [10, 10]})``;
            a section's name takes a dict of its keys, merged into the section
            (``cfg.replace(noise={"seed": 3})``). None puts an optional key to None (off).

        Returns
        -------
        Config
            The validated configuration; this one is left as it is.

        Raises
        ------
        ConfigError
            A key is not a dotted config key or names no section, or a value is invalid: a
            :class:`ConfigError` naming the field, as a config file's error does.
        """
        data = self.to_dict()
        for key, value in changes.items():
            parts = key.split(".")
            if not all(parts):
                raise ConfigError(f"{key}: not a dotted config key")
            node = data
            for part in parts[:-1]:
                child = node.get(part)
                if not isinstance(child, dict):
                    raise ConfigError(f"{key}: unknown key ({part!r} is not a section)")
                node = child
            if isinstance(value, dict) and isinstance(node.get(parts[-1]), dict):
                node[parts[-1]] = {**node[parts[-1]], **value}
            else:
                node[parts[-1]] = value
        return validate(data)


def available_presets() -> list[str]:
    """The names of the bundled presets (``--preset``), sorted.

    Returns
    -------
    list of str
        The presets' names (the stems of ``rehab_ilc/presets/*.toml``), sorted.
    """
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def preset_dict(name: str) -> dict:
    """The raw data of preset ``name`` (its TOML, with ``preset`` set to the name).

    Parameters
    ----------
    name : str
        The preset's name (one of :func:`available_presets`).

    Returns
    -------
    dict
        The preset's TOML data, with ``preset`` set to the name; not validated.

    Raises
    ------
    ConfigError
        No bundled preset has that name (the message suggests a close one and lists them all).
    """
    path = PRESET_DIR / f"{name}.toml"
    if not path.is_file():
        import difflib

        names = available_presets()
        close = difflib.get_close_matches(name.lower() if isinstance(name, str) else "", names, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"preset: unknown preset {name!r}{hint}; available: {', '.join(names)}")
    with path.open("rb") as f:
        data = tomllib.load(f)
    data["preset"] = name
    return data


def deep_merge(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``; a value of None removes the key (back to its default).

    Parameters
    ----------
    base : dict
        The data merged onto; not modified.
    over : dict
        The data that wins: nested dicts merge key by key, any other value replaces the one in
        ``base``, and None removes the key.

    Returns
    -------
    dict
        The merged data (a deep copy: it shares nothing with either input).
    """
    out = copy.deepcopy(base)
    for k, v in over.items():
        if v is None:
            out.pop(k, None)
        elif isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def parse_set(item: str) -> dict:
    """``"arm.masses=[1.6,1.2]"`` -> ``{"arm": {"masses": [1.6, 1.2]}}``; the value is TOML.

    A bare word is a string (``controller.kind=pd``, ``simulation.keep_trials=none``). TOML
    has no null: to put a key back to its default (for optional features such as
    ``controller.q_filter_cutoff``, off) use ``--unset`` (:func:`load_config`'s ``unset``).

    Parameters
    ----------
    item : str
        One ``--set`` item, ``dotted.key=value``.

    Returns
    -------
    dict
        The nested data the item sets, ready for :func:`deep_merge`; not validated.

    Raises
    ------
    ConfigError
        No ``=``, an empty key or key part, a key of too many dotted parts, or a value nested
        too deep or an integer too long.
    """
    if "=" not in item:
        raise ConfigError(f"--set: expected dotted.key=value, got {item!r}")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set: bad key in {item!r}")
    if key.count(".") >= tomlfile.MAX_NESTING:  # every key has a few parts; the merge recurses per part
        raise ConfigError(
            f"--set: {tomlfile.dotted(key.split('.'))}: a key may have at most {tomlfile.MAX_NESTING} dotted parts"
        )
    try:
        value = _toml_value(raw)
    except tomlfile.TomlLimitError as err:  # nested too deep, or an integer past 4300 digits
        raise ConfigError(f"--set: {key}: {err.what}") from None
    out: dict = {}
    node = out
    parts = key.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out


def _unset_key(data: dict, key: str) -> dict:
    """``data`` without ``key`` (dotted), which must name a field of :class:`Config`."""
    parts = key.strip().split(".")
    model: object = Config  # then each field's annotation: a section's model, or a value's type
    for i, part in enumerate(parts):
        fields = model.model_fields if isinstance(model, type) and issubclass(model, BaseModel) else {}
        if part not in fields:
            where = ".".join(parts[:i]) or "the configuration"
            allowed = ", ".join(fields) if fields else "no keys below it"
            raise ConfigError(f"--unset: must name a key of {where} ({allowed}), got {key!r}")
        model = fields[part].annotation
    out = copy.deepcopy(data)
    node = out
    for part in parts[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            return out
        node = child
    node.pop(parts[-1], None)
    return out


def _toml_value(raw: str):
    try:
        return tomlfile.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        # a bare word is taken as a string: --set controller.kind=pd
        return raw.strip()


def section_model_of(annotation) -> type[BaseModel] | None:
    """The section model of a field's annotation.

    Parameters
    ----------
    annotation : type
        A field's annotation (``Config.model_fields[name].annotation``).

    Returns
    -------
    type or None
        The model itself, or the model of an optional section (``daq: DaqConfig | None``);
        None for a value.
    """
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    args = getattr(annotation, "__args__", ())
    return next((a for a in args if isinstance(a, type) and issubclass(a, BaseModel)), None)


def toml_key(key: str) -> str:
    """``key`` as a message names it: as given, or quoted with its escapes as TOML spells it
    where it would not be seen (the empty key ``""``, a control character ``"\\r"``, a leading
    or trailing space).

    Parameters
    ----------
    key : str
        One key.

    Returns
    -------
    str
        The key, bare or quoted.
    """
    import json

    visible = key and key.isprintable() and key.strip() == key
    return key if visible else json.dumps(key, ensure_ascii=False)


def _field_path(loc) -> str:
    """The dotted field of a pydantic error location, walked along the models: a key of a
    section (known or not) is kept as given; below a field, list indices are kept and the
    union branch an error was tried as is dropped (``simulation.keep_trials.constrained-int``
    -> ``simulation.keep_trials``)."""
    parts: list[str] = []
    model: type[BaseModel] | None = Config
    for p in loc:
        if model is not None:
            parts.append(toml_key(str(p)))
            fields = model.model_fields
            annotation = fields[p].annotation if p in fields else None
            model = section_model_of(annotation)
        elif isinstance(p, int):
            parts.append(str(p))
    return ".".join(parts)


def _shown(value) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _format_validation_error(err: ValidationError) -> str:
    """One line: ``field: what is allowed, got value`` for each bad field, joined by "; "."""
    by_field: dict[str, dict] = {}
    for e in err.errors():
        path = _field_path(e["loc"])
        msg = e["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        entry = by_field.setdefault(path, {"msgs": [], "input": e.get("input"), "types": set()})
        entry["types"].add(e["type"])
        if e["type"] == "extra_forbidden":
            section_model = _section_model(path.rsplit(".", 1)[0]) if "." in path else Config
            keys = ", ".join(section_model.model_fields) if section_model is not None else ""
            msg = "unknown key" + (f" (allowed: {keys})" if keys else "")
        if msg not in entry["msgs"]:
            entry["msgs"].append(msg)
    lines = []
    for path, entry in by_field.items():
        msg = " or ".join(entry["msgs"])
        value = entry["input"]
        line = msg if not path or msg.startswith(path) else f"{path}: {msg}"
        if "extra_forbidden" not in entry["types"] and "got" not in msg and not isinstance(value, dict):
            line += f", got {_shown(value)}"
        if isinstance(value, str) and value.strip().lower() == "none" and "extra_forbidden" not in entry["types"]:
            # --set key=none is the string "none": TOML has no null
            section, _, key = path.rpartition(".")
            model = _section_model(section) if section else Config
            field = model.model_fields.get(key) if model is not None else None
            if field is not None and field.default is None:
                line += f" (TOML has no null: to turn {path} off, its default, use --unset {path})"
            else:
                line += f" (to put {path} back to its default, use --unset {path})"
        lines.append(line)
    return join_errors(lines)


def join_errors(lines: list[str], shown: int = 5) -> str:
    """The first ``shown`` of ``lines`` joined by "; ", and how many more there are (a list of
    thousands of bad entries is one short line, not thousands).

    Parameters
    ----------
    lines : list of str
        The error messages, one per bad entry.
    shown : int, optional
        How many of them the line shows.

    Returns
    -------
    str
        One line, ending ``; and N more`` when some were left out.
    """
    more = len(lines) - shown
    return "; ".join(lines[:shown]) + (f"; and {more} more" if more > 0 else "")


def _section_model(path: str) -> type[BaseModel] | None:
    model: object = Config
    for part in path.split("."):
        fields = model.model_fields if isinstance(model, type) and issubclass(model, BaseModel) else {}
        if part not in fields:
            return None
        model = fields[part].annotation
        # an optional section (``daq: DaqConfig | None``): its model
        model = next(
            (a for a in getattr(model, "__args__", ()) if isinstance(a, type) and issubclass(a, BaseModel)), model
        )
    return model if isinstance(model, type) and issubclass(model, BaseModel) else None


def validate(data: dict) -> Config:
    """Config from a plain dict, raising :class:`ConfigError` naming every bad field.

    Parameters
    ----------
    data : dict
        The configuration as plain data (as :meth:`Config.to_dict` gives or a TOML file holds).

    Returns
    -------
    Config
        The validated configuration.

    Raises
    ------
    ConfigError
        A value is invalid or a key unknown; one line naming each bad field, its allowed range
        and the value given.
    """
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err)) from None
    except ValueError as err:  # raised by model constructors inside validators
        raise ConfigError(" ".join(str(err).split())) from None


def with_device(cfg: Config, name: str) -> Config:
    """``cfg`` with its ``[device.<name>]`` section: its own, or the section's defaults (the
    wiring the backend's docs page shows), validated with the rest of the configuration, so
    that a default wiring that cannot hold the session's limits is refused before anything
    opens.

    Parameters
    ----------
    cfg : Config
        The session's configuration.
    name : {"daq", "canopen"}
        The device section.

    Returns
    -------
    Config
        ``cfg`` itself when it has the section; else a copy with the section's defaults.

    Raises
    ------
    ConfigError
        The defaults do not fit this configuration (named as the section's keys).
    """
    if getattr(cfg.device, name) is not None:
        return cfg
    data = cfg.to_dict()
    data["device"] = {**data.get("device", {}), name: {}}
    return validate(data)


def load_config(
    path: str | Path | None = None,
    preset: str | None = None,
    overrides: list[str] | None = None,
    unset: list[str] | None = None,
) -> Config:
    """Resolve defaults < preset < file < overrides into a validated :class:`Config`.

    Parameters
    ----------
    path : path-like, optional
        A TOML config file, merged on the preset.
    preset : str, optional
        A bundled preset's name (:func:`available_presets`).
    overrides : list of str, optional
        ``dotted.key=value`` items (:func:`parse_set`), merged last, in order.
    unset : list of str, optional
        Dotted keys put back to their defaults (whatever the preset or the file set), which must
        not also be overridden.

    Returns
    -------
    Config
        The validated configuration.

    Raises
    ------
    ConfigError
        An unknown preset; a file missing, unreadable, not UTF-8, not valid TOML or too large
        or nested too deep; a bad ``--set`` item or ``--unset`` key, or a key both set and
        unset; an invalid value or unknown key.
    """
    data: dict = {}
    if preset:
        data = preset_dict(preset)
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"CONFIG: no such file {str(path)!r}")
        try:
            data = deep_merge(data, tomlfile.read(path))
        except tomlfile.TomlLimitError as err:  # too large, nested too deep, an integer past 4300 digits
            raise ConfigError(f"CONFIG: {path}: {err}") from None
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(
                f"CONFIG: must be a TOML file, got {path}, which is not valid TOML: {' '.join(str(err).split())}"
            ) from None
        except UnicodeDecodeError as err:
            raise ConfigError(
                f"CONFIG: must be UTF-8 text (TOML), got {path}, which is not: byte "
                f"0x{err.object[err.start]:02x} at offset {err.start}"
            ) from None
        except OSError as err:
            raise ConfigError(f"CONFIG: must be a readable file, got {path} ({err.strerror or err})") from None
    set_keys = [item.split("=", 1)[0].strip() for item in overrides or []]
    for key in unset or []:
        if key.strip() in set_keys:
            raise ConfigError(f"--unset: must not name a key that --set also gives, got {key.strip()!r}")
        data = _unset_key(data, key)
    for item in overrides or []:
        data = deep_merge(data, parse_set(item))
    return validate(data)
