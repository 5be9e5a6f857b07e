"""The configuration reference, generated from the config models: every key with its type,
allowed values, default and meaning (``docs/configuration.md``; ``python -m
rehab_ilc.io.config_reference docs/configuration.md`` writes it, and a test checks that the
page is what this module makes, so it cannot drift from the models)."""

from __future__ import annotations

import sys
import types
import typing

from .config import section_model_of

# what each key means (SI units, radians); a test checks that every key of the models has one
DESCRIPTIONS = {
    "arm.masses": "link masses m_i (kg)",
    "arm.lengths": "link lengths l_i (m)",
    "arm.com": "centre-of-mass distances lc_i from the proximal joint (m)",
    "arm.inertias": "inertias I_i about the centres of mass (kg m^2)",
    "arm.gravity": "g (m/s^2)",
    "trajectory.kind": "`paper_sinusoid`, `minimum_jerk`, `periodic_spline`",
    "trajectory.duration": "trial length T (s)",
    "trajectory.amplitude": "sinusoid amplitude per joint (rad): `offset + amplitude sin(2 pi f t + phase)`; the exercise's angles stay within +-1000 rad",
    "trajectory.frequency": "sinusoid frequency f (Hz)",
    "trajectory.phase": "sinusoid phase per joint (rad)",
    "trajectory.offset": "sinusoid offset per joint (rad); the exercise's angles stay within +-1000 rad",
    "trajectory.start": "minimum-jerk reach: start posture (rad), within +-1000 rad",
    "trajectory.goal": "minimum-jerk reach: goal posture (rad), within +-1000 rad",
    "trajectory.via_points": "periodic spline via points [[q1, q2], ...] (rad), within +-1000 rad",
    "controller.kind": "the control law (see Controllers)",
    "controller.kp": "diagonal of K_P (N m/rad)",
    "controller.kd": "diagonal of K_D (N m s/rad)",
    "controller.ki": "diagonal of K_I (N m/(rad s)), the `pid` law",
    "controller.gamma": "Gamma: scalar, diagonal list or SPD matrix; entries at most 1e12",
    "controller.switching": "the switching column of phi: `sign` (eq. 5 as printed) or the boundary layer `sat(e'/eps)`",
    "controller.eps": "boundary-layer width (rad/s)",
    "controller.regressor": "psi: `paper`, `gravity`, `none`",
    "controller.projection": "project theta onto the box [-theta_bound, theta_bound]",
    "controller.theta_bound": "the box's half-width: a scalar or one value per component of theta",
    "controller.forgetting": "lambda in [0, 1)",
    "controller.l_p": "PID-type ILC learning gain on e (N m/rad)",
    "controller.l_i": "PID-type ILC learning gain on int e (N m/(rad s))",
    "controller.l_d": "PID-type ILC learning gain on e' (N m s/rad); the D-type ILC's gain",
    "controller.lookahead": "the feedforward learns e(t + dt): the torque held over [t_i, t_i+1) first shows at t_i+1",
    "controller.q_filter_cutoff": "zero-phase Butterworth Q-filter between trials, -3 dB frequency of one pass (Hz); absent: no filter",
    "controller.q_filter_order": "the Q-filter's Butterworth order (one pass)",
    "controller.q_filter_edges": "the Q-filter at the trial's ends: `auto` (`periodic` for an exercise that ends as it starts, else `gust`), `gust` (Gustafsson's initial conditions), `odd` (odd reflection), `periodic`",
    "simulation.dt": "control period (s)",
    "simulation.substeps": "fixed RK4 steps per control period",
    "simulation.iterations": "trials in the session",
    "simulation.initial_error": "added to the desired initial angles at every trial (rad)",
    "simulation.initial_velocity_error": "added to the desired initial velocities at every trial (rad/s)",
    "simulation.max_error": "divergence bound: a trial whose angle error q_d - q exceeds it at either joint is cut as diverged (rad)",
    "simulation.stability_check": "`error`, `warn`, `off`",
    "simulation.keep_trials": "full time series kept for `all`, `none`, `ends` (first and last) or every n-th trial",
    "simulation.max_memory": "bytes a session's time series may take (refused beyond, before allocating)",
    "noise.position_std": "angle sensor noise, standard deviation (rad)",
    "noise.position_quantum": "angle quantisation step (rad; 0: none; at most 2 % of the narrowest joint range)",
    "noise.velocity_std": "velocity sensor noise, standard deviation (rad/s)",
    "noise.velocity_quantum": "velocity quantisation step (rad/s; 0: none; at most 2 % of safety.max_velocity)",
    "noise.seed": "seed of the session's random inputs",
    "imu.enabled": 'the joint angles and rates from an IMU on each link, fused by `imufusion` (needs `pip install ".[imu]"`), instead of encoders',
    "imu.sample_rate": "the IMUs' output rate (Hz; divides 1 / `simulation.dt`); the angles are held between samples",
    "imu.mount": "each unit's distance from its link's joint (m; on the link)",
    "imu.gyro_noise": "gyro white noise density, per axis (rad/s/sqrt(Hz))",
    "imu.gyro_bias": "the gyros' turn-on offset left after calibration, standard deviation per axis (rad/s)",
    "imu.gyro_bias_walk": "the gyro offset's random walk (rad/s/sqrt(s))",
    "imu.accel_noise": "accelerometer white noise density, per axis (m/s^2/sqrt(Hz))",
    "imu.gain": "Fusion's accelerometer feedback gain",
    "imu.acceleration_rejection": "the accelerometer's error past which Fusion ignores it (rad; 0: never ignored)",
    "imu.settle_time": "how long the units rest, fused, before a session's (or a reset trial's) first sample (s)",
    "imu.seed": "seed of the IMUs' noise and offsets",
    "disturbance.repeating_amplitude": "disturbance torque the same every trial, amplitude per joint (N m)",
    "disturbance.repeating_frequency": "its frequency (Hz)",
    "disturbance.repeating_phase": "its phase per joint (rad)",
    "disturbance.repeating_offset": "its offset per joint (N m)",
    "disturbance.nonrepeating_std": "disturbance torque new every trial, Gaussian, standard deviation per joint (N m)",
    "disturbance.nonrepeating_cutoff": "its first-order low-pass (Hz; absent: white)",
    "patient.enabled": "the patient's limb through the cuff",
    "patient.masses": "limb segment masses (kg)",
    "patient.com": "limb centre-of-mass distances (m)",
    "patient.inertias": "limb segment inertias (kg m^2)",
    "patient.gravity": "gravity on the limb (m/s^2; 0: the weight carried in a sling)",
    "patient.stiffness": "joint stiffness K (N m/rad)",
    "patient.damping": "joint damping B (N m s/rad; absent: 0.05 K)",
    "patient.rest_posture": "posture the stiffness pulls towards, q_rest (rad)",
    "patient.spasticity_gain": "velocity-dependent resistance k_s above the threshold (N m s/rad)",
    "patient.spasticity_threshold": "the spasticity's velocity threshold v_th (rad/s)",
    "patient.voluntary_amplitude": "the patient's voluntary torque, sinusoid amplitude per joint (N m)",
    "patient.voluntary_frequency": "its frequency (Hz)",
    "patient.voluntary_phase": "its phase per joint (rad)",
    "patient.pulse_start": "a voluntary torque pulse (the patient fights back): its start (s)",
    "patient.pulse_duration": "the pulse's duration (s)",
    "patient.pulse_torque": "the pulse's torque per joint (N m)",
    "patient.variation": "the stiffness from trial to trial: `none`, `drift` or `jump`",
    "patient.variation_fraction": "how much of K varies",
    "contact.stiffness": "cuff stiffness K_c (N/m)",
    "contact.damping": "cuff damping B_c (N s/m)",
    "contact.strap_stiffness": "upper-arm strap on joint 1, stiffness (N m/rad)",
    "contact.strap_damping": "the strap's damping (N m s/rad)",
    "contact.sensor_std": "force sensor noise, standard deviation (N)",
    "contact.sensor_offset": "force sensor offset per axis (N)",
    "contact.sensor_cutoff": "force sensor first-order low-pass (Hz; 0: raw; at least 10 Hz and 10 x the "
    "exercise's highest frequency)",
    "actuator.kind": "`ideal` torque or `pam` (pneumatic muscles, eq. 3)",
    "actuator.muscle": "muscle model: `linear` (eq. 3) or `tondu_lopez`",
    "actuator.moment_arm": "pulley radius per joint (m)",
    "actuator.muscles_per_side": "muscles per side of each joint",
    "actuator.contraction": "the muscles' contraction at the mid posture, zeta_0",
    "actuator.contraction_per_rad": "contraction per radian of the joint, d eps / d q",
    "actuator.mid_posture": "the posture of equal contraction (rad)",
    "actuator.max_contraction": "maximum contraction eps_max",
    "actuator.max_pressure": "the valves' range (bar)",
    "actuator.lag": "the valves' first-order lag (s)",
    "actuator.dead_time": "the valves' dead time (s), at most 1000 control periods",
    "actuator.antagonist": "the antagonist group: `vent` or `precharge`",
    "actuator.lag_compensation": "lead-lag compensation of the valves' lag on the command",
    "actuator.compensation_filter": "the compensation's filter time constant T_f (s)",
    "impedance.m_d": "target inertia M_d of eq. 4, per joint (kg m^2)",
    "impedance.c_d": "target damping C_d (N m s/rad)",
    "impedance.s_d": "target stiffness S_d (N m/rad)",
    "impedance.f_d_offset": "desired contact force F_d in task space, offset per axis (N)",
    "impedance.f_d_amplitude": "F_d's sinusoid amplitude per axis (N)",
    "impedance.f_d_frequency": "F_d's frequency (Hz)",
    "impedance.f_d_phase": "F_d's phase per axis (rad)",
    "impedance.force_feedforward": "the combined law cancels the measured force",
    "safety.max_contact_force": "contact force limit (N): the trial is cut at it",
    "safety.yield_fraction": "the controller yields from this fraction of the limit",
    "safety.yield_scale": "what is left of the push at the limit",
    "safety.joint_min": "the real-time supervisor's lower joint limits (rad)",
    "safety.joint_max": "its upper joint limits (rad)",
    "safety.max_velocity": "its velocity limit (rad/s)",
    "safety.max_pressure": "its pressure limit (bar)",
    "safety.force_stop": "protective stop on the force limit: `hold` or `vent`",
    "safety.hold_force_margin": "a stop's hold vents once the force passes max_contact_force plus this (N)",
    "safety.stale_cycles": "cycles of lost or stale data before a stop",
    "safety.max_skipped_samples": "samples a late cycle may skip before a stop",
    "safety.max_round_trip": "the link's round trip (s: a command sent until the sample echoing it is read) "
    "above this on 10 new samples in a row stops the session (vent); at least 3 x `simulation.dt`",
    "calibration.kp": "K_P of the calibration phases' PID position loop: zeroing, range-of-motion moves, stretch test (N m/rad)",
    "calibration.ki": "K_I of that loop, taking up the arm's weight (N m/(rad s))",
    "calibration.kd": "K_D of that loop (N m s/rad)",
    "realtime.rest": "rest between trials (s)",
    "realtime.run_down": "the rest's first part, a run-down from the trial's end state (s)",
    "realtime.run_up": "the rest's last part, a run-up into the next trial (s; run_down + run_up <= rest)",
    "realtime.home_time": "homing at the start (s)",
    "realtime.hold_kp": "the hold law's K_P (inverse dynamics + PID, in rests, run-ups and homing)",
    "realtime.hold_kd": "the hold law's K_D",
    "realtime.hold_ki": "the hold law's K_I",
    "realtime.hold_force_compensation": "with a patient, the hold law subtracts the measured cuff load J^T F_m",
    "realtime.late_policy": "a late cycle: skip the samples the `device`'s own counter moved past, `skip` by the wall clock, or `run` them late",
    "realtime.max_late_samples": "a trial with more late samples is not learned from (absent: learn from all)",
    "realtime.late_settle": "the samples from a late one to this many seconds after it are not learned from (absent: all are)",
    "realtime.spin": "busy-wait before each deadline (s)",
    "realtime.priority": "the loop's scheduling: 0 the normal scheduler, 1-99 SCHED_FIFO at that priority (needs root or CAP_SYS_NICE); the rig's serve loop takes its own config's",
    "realtime.watchdog": "the rig's watchdog (s)",
    "realtime.seed": "the rig's noise seed",
    "realtime.preflight": "the empty deadline loop run before a session, to tell whether the machine holds the period (s; 0: skip)",
    "realtime.lsl": "Lab Streaming Layer outlets of the state and force (needs `pylsl`)",
    "realtime.lsl_name": "the streams' name prefix",
    "rig.max_torque": "the rig's own torque limit per joint (N m)",
    "rig.max_pressure": "the rig's own pressure limit (bar; absent: `actuator.max_pressure`)",
    "rig.on_excess": "a command beyond the limits: `clamp` it, or `vent` and latch the rig",
    "rig.joint_min": "the rig's lower joint limits on what its sensors read (rad): beyond, it vents and latches until a reset",
    "rig.joint_max": "its upper joint limits (rad)",
    "rig.max_velocity": "its velocity limit (rad/s)",
    "rig.limit_margin": "how far past a session's own joint limits (its safety.joint_min/joint_max) the rig lets the arm go before it vents and latches (rad)",
    "rig.velocity_margin": "how far past a session's safety.max_velocity the rig lets a joint go before it vents and latches (rad/s)",
    "rig.max_contact_force": "the rig's own limit on the magnitude of the measured contact force: above it the rig vents and latches (N)",
    "rig.force_margin": "how far past a session's safety.max_contact_force the measured contact force may go before the rig vents and latches (N)",
    "rig.session_timeout": "a session that sent nothing valid for this long ends, and the rig is free for another controller (s)",
    "controller.theta_update": "`in_trial` (eq. 5 as printed) or `between_trials` (the previous-trial form, with look-ahead)",
    "controller.learning_shift": "look-ahead of the between-trial theta update (s)",
    "controller.regressor_state": "psi evaluated on the `measured` state or on the tracked `reference`",
    "device.canopen.nodes": "the node ids of the joint 1 and joint 2 drives (CiA 402), 1-127",
    "device.canopen.master": "the controller's own node id (its heartbeat, which the drives consume, is COB-ID 0x700 + master)",
    "device.canopen.counts_per_rad": "the drives' position scaling: counts of position actual value (0x6064) per rad",
    "device.canopen.velocity_per_rad_s": "the drives' velocity scaling: units of velocity actual value (0x606C) per rad/s",
    "device.canopen.rated_torque": "each drive's rated torque (N m, 0x6076): target and actual torque (0x6071, 0x6077) are in thousandths of it",
    "device.canopen.heartbeat": "every node's heartbeat producer time (s)",
    "device.canopen.heartbeat_timeout": "a drive that hears no heartbeat of the controller for this long quick-stops; a drive silent for this long stops the session (s)",
    "device.daq.device": "the card's name as NI MAX (or the DAQ twin) shows it; every channel's name starts with it",
    "device.daq.watchdog": "the card's watchdog timer (s): without a reset from the controller for this long, the card itself sets every valve to its vent value",
    "device.daq.valves.channels": "the valves' analog outputs, one per muscle group in the model's order (joint 1 flexor, extensor, joint 2 flexor, extensor)",
    "device.daq.valves.bar_per_volt": "the valves' scaling: set-point (bar) per volt above the offset",
    "device.daq.valves.offset": "the output (V) for a set-point of 0 bar",
    "device.daq.valves.vent": "the output (V) that vents a valve: open's first value, safe_state's and the watchdog's expiration state",
    "device.daq.valves.range": "the volts the outputs may take [min, max]; a set-point beyond it is refused and the valves vent",
    "device.daq.pressure.channels": "the pressure sensors' analog inputs, in the valves' order",
    "device.daq.pressure.bar_per_volt": "the sensors' scaling (bar per volt above the offset)",
    "device.daq.pressure.offset": "the input (V) at 0 bar",
    "device.daq.pressure.range": "the inputs' range [min, max] (V); a reading at its rail stops the session naming the channel",
    "device.daq.force.channels": "the force sensor's analog inputs, one per axis (3)",
    "device.daq.force.calibration": "the sensor's calibration matrix (2 x 3, N/V): contact force x, y in the base frame from the three axes' volts above their offsets",
    "device.daq.force.offset": "each axis's input (V) at zero force",
    "device.daq.force.range": "the inputs' range [min, max] (V); must hold safety.max_contact_force along x and y",
    "device.daq.angles.channels": "the joint angle sensors' analog inputs (IMU or potentiometer outputs), one per joint",
    "device.daq.angles.per_volt": "the angle per volt above the offset (rad/V), in the model's joint convention (negative: a sensor mounted the other way)",
    "device.daq.angles.offset": "the input (V) at 0 rad",
    "device.daq.angles.range": "the inputs' range [min, max] (V); must hold safety.joint_min..joint_max",
    "device.daq.velocities.channels": "the joint rate sensors' analog inputs (gyro or tachometer outputs), one per joint",
    "device.daq.velocities.per_volt": "the rate per volt above the offset (rad/s per V), in the model's joint convention",
    "device.daq.velocities.offset": "the input (V) at 0 rad/s",
    "device.daq.velocities.range": "the inputs' range [min, max] (V); must hold +-safety.max_velocity",
}

INTRO = """# Configuration

A configuration is TOML. `--preset` starts from a preset, a CONFIG file overrides it, and
`--set dotted.key=value` overrides both (the value in TOML: `--set arm.masses=[1.6,1.2]`; a
bare word is a string, `--set controller.kind=pd`); `--unset dotted.key` puts a key back to its
default, which turns an optional feature off (`--unset controller.q_filter_cutoff`). From
Python, `rehab_ilc.load_config(preset=...)` and `Config.replace(**{"dotted.key": value})` do
the same, each result validated.

Unknown keys and invalid values are refused in one line naming the field, the allowed range and
the value (`controller.kp.1: Input should be greater than 0, got 0`; exit code 2 on the command
line), before any work starts. A session whose time series would not fit in
`simulation.max_memory` is refused the same way, with the estimate and the settings that set
it. `rehab-ilc presets` lists the presets; a run writes its resolved configuration to
`config.toml`, which reproduces it.

This page is generated from the configuration models (`python -m rehab_ilc.io.config_reference
docs/configuration.md`); "pair" is a list of two values, one per joint (or per axis x, y for
forces).
"""


def _number(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _constraints(metadata) -> list[str]:
    out = []
    for m in metadata:
        for attr, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            if hasattr(m, attr) and getattr(m, attr) is not None:
                out.append(f"{sym} {_number(getattr(m, attr))}")
    return out


def _type(annotation, metadata=()) -> tuple[str, str]:
    """``(type, allowed)`` of a field's annotation, in words."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Annotated:
        return _type(args[0], tuple(metadata) + tuple(m for a in args[1:] for m in getattr(a, "metadata", [a])))
    if origin is typing.Literal:
        return "string", ", ".join(f"`{a}`" for a in args)
    if origin is typing.Union or origin is types.UnionType:
        parts = [_type(a) for a in args if a is not type(None)]
        optional = type(None) in args
        kind = " or ".join(p[0] for p in parts) + (" or absent" if optional else "")
        allowed = "; ".join(p[1] for p in parts if p[1])
        return kind, allowed
    if origin is list:
        inner, allowed = _type(args[0]) if args else ("value", "")
        lengths = [getattr(m, "min_length", None) for m in metadata] + [
            getattr(m, "max_length", None) for m in metadata
        ]
        plural = inner + "s" if " " not in inner else f"({inner})"
        if 2 in lengths:
            return f"pair of {plural}", allowed
        return f"list of {plural}", allowed
    if annotation is bool:
        return "bool", "true, false"
    names = {float: "float", int: "integer", str: "string"}
    return names.get(annotation, getattr(annotation, "__name__", str(annotation))), ", ".join(_constraints(metadata))


def _default(field) -> str:
    value = field.default_factory() if field.default_factory is not None else field.default
    if value is None:
        return "absent (off)"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f"`{value}`"
    if isinstance(value, list):
        return (
            "["
            + ", ".join(
                _number(v) if not isinstance(v, list) else "[" + ", ".join(map(_number, v)) + "]" for v in value
            )
            + "]"
        )
    return _number(value)


def sections():
    """``(section name, its model)`` of every section of :class:`~rehab_ilc.io.config.Config`
    that has keys of its own, nested ones (``device.daq.valves``) included.

    Returns
    -------
    list of tuple
        ``(name, model)`` pairs: each section's dotted key (str) and its pydantic model class,
        in the order of the fields of :class:`~rehab_ilc.io.config.Config`, a section before
        the sections inside it.
    """
    from .config import Config

    out = []

    def walk(prefix, model):
        fields = model.model_fields.items()
        if prefix and any(section_model_of(f.annotation) is None for _, f in fields):
            out.append((prefix, model))
        for key, f in fields:
            sub = section_model_of(f.annotation)
            if sub is not None:
                walk(f"{prefix}.{key}" if prefix else key, sub)

    walk("", Config)
    return out


def keys() -> list[str]:
    """Every dotted key of the configuration models.

    Returns
    -------
    list of str
        ``section.key`` for every field of every section that is not a section itself, in the
        models' order.
    """
    return [
        f"{name}.{key}"
        for name, model in sections()
        for key, f in model.model_fields.items()
        if section_model_of(f.annotation) is None
    ]


def reference_markdown() -> str:
    """The configuration reference page.

    Returns
    -------
    str
        The Markdown of ``docs/configuration.md``: the introduction, then per section a table of
        every key's type, allowed values, default and meaning.
    """
    from ..control.registry import LAWS

    out = [INTRO]
    for name, model in sections():
        doc = (model.__doc__ or "").strip().splitlines()[0] if model.__doc__ else ""
        out += [f"## `[{name}]`", "", doc, "", "| key | type | allowed | default | meaning |", "|---|---|---|---|---|"]
        for key, field in model.model_fields.items():
            if section_model_of(field.annotation) is not None:
                continue  # a section of its own, below
            kind, allowed = _type(field.annotation, field.metadata)
            if f"{name}.{key}" == "controller.kind":
                allowed = ", ".join(f"`{law}`" for law in LAWS)
            meaning = DESCRIPTIONS.get(f"{name}.{key}", "").replace("|", "\\|")
            out.append(f"| `{key}` | {kind} | {allowed.replace('|', '/')} | {_default(field)} | {meaning} |")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


if __name__ == "__main__":  # pragma: no cover
    text = reference_markdown()
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w", encoding="utf-8") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
