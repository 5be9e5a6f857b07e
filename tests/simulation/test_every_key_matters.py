"""A config key that is silently ignored is a bug: every key of :class:`Config` must change
what it configures.

Every dotted key (found by walking the pydantic models, so a key added later fails
:func:`test_every_key_is_covered_or_exempt` until it is listed) is either

* in :data:`CASES`: a scenario (a preset and its overrides, run one way), a perturbation of
  that one key, and the quantity compared, one on which the key acts; the perturbed run must
  move that quantity by clearly more than rounding (:func:`assert_changes`); or
* in :data:`EXEMPT`, with the reason it changes no result and where that is tested instead.

Each scenario's base run is computed once per module (:func:`base`), and sessions are short
(two trials at 1 ms), so the whole module takes seconds.
"""

from __future__ import annotations

import functools
import os
import socket
import tempfile
import time
import typing
import warnings
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
from pydantic import BaseModel

from rehab_ilc.io.config import Config, load_config
from rehab_ilc.realtime.device import PausingDevice, SimulatedDevice
from rehab_ilc.realtime.loop import RealtimeSession
from rehab_ilc.simulation.session import simulate

pytestmark = pytest.mark.slow  # a session per config key

# A relative change below this is rounding, not a key acting: the same computation in another
# order, or through another cache, moves the last bits of a result without changing it.
REL_CHANGE = 1e-6


def assert_changes(a, b, what: str) -> None:
    """Assert that ``b`` differs from ``a`` by more than :data:`REL_CHANGE` relative to their
    largest magnitude (a different shape is a change; NaN equals NaN where both have it)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        return
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    if np.any(nan_a != nan_b):
        return
    ok = ~nan_a
    change = float(np.max(np.abs(a[ok] - b[ok]), initial=0.0))
    scale = float(max(np.max(np.abs(a[ok]), initial=0.0), np.max(np.abs(b[ok]), initial=0.0)))
    assert change > REL_CHANGE * scale and change > 0.0, (
        f"{what}: changed by {change:.3g} against a magnitude of {scale:.3g} "
        f"(relative {change / scale if scale else 0.0:.3g}, needs > {REL_CHANGE:g})"
    )


def config_keys(model: type[BaseModel] = Config, prefix: str = "") -> list[str]:
    """The dotted keys of ``model``, its sections walked recursively (a section is a field
    whose type is a pydantic model, also inside Optional)."""
    keys = []
    for name, field in model.model_fields.items():
        sections = [
            t
            for t in (field.annotation, *typing.get_args(field.annotation))
            if isinstance(t, type) and issubclass(t, BaseModel)
        ]
        if sections:
            keys += config_keys(sections[0], f"{prefix}{name}.")
        else:
            keys.append(f"{prefix}{name}")
    return keys


# ---- devices for the real-time loop ----------------------------------------------------------
class FreezingDevice(SimulatedDevice):
    """Stands still for ``length`` periods from its ``at``-th write: no sample taken, no command
    applied, the same measurement again (sensor data gone stale)."""

    def __init__(self, cfg, at: int = 300, length: int = 10):
        super().__init__(cfg)
        self.at, self.length, self.writes, self.frozen, self.last = at, length, 0, False, None

    def write(self, command):
        self.writes += 1
        self.frozen = self.at <= self.writes < self.at + self.length
        if not self.frozen:
            super().write(command)

    def read(self):
        if not (self.frozen and self.last is not None):
            self.last = super().read()
        return self.last


class SlowLinkDevice(SimulatedDevice):
    """Every sample read reports a round trip of 15 ms: a slow link to the device."""

    def read(self):
        m = super().read()
        m.round_trip = 0.015
        return m


def _pauses(cfg) -> dict:
    """Two 10-period pauses of the controller in trial 1 (after homing and the first rest):
    the device runs on with the last command, its counter moving on."""
    rt, dt = cfg.realtime, cfg.simulation.dt
    first = round((rt.home_time + rt.rest) / dt)
    return {first + 300: 10, first + 600: 10}


# ---- how a scenario runs ---------------------------------------------------------------------
def _loop(cfg, device, home=True):
    result = RealtimeSession(cfg, device, realtime=False, home=home, stop_hold=0.2).run()
    return SimpleNamespace(result=result, device=device)


def _rig(cfg, probe):
    """A rig server in process (its socket on a free loopback port, its key in a temporary
    directory), ``probe(rig)`` run on it through the methods its serve loop calls each tick."""
    from rehab_ilc.realtime.rig import RigServer

    with tempfile.TemporaryDirectory() as tmp:
        rig = RigServer(cfg, 0, log=None, key_file=os.path.join(tmp, "rig.key"))
        try:
            return SimpleNamespace(probe=np.asarray(probe(rig), dtype=float))
        finally:
            rig.close()


def _clamp_torque(rig):
    from rehab_ilc.realtime import packets

    rig._clamp(packets.M_TORQUE, (50.0, -50.0, 0.0, 0.0))
    return rig.cmd.copy()


def _clamp_pressure(rig):
    from rehab_ilc.realtime import packets

    rig._clamp(packets.M_PRESSURE, (6.0, 1.0, 5.5, 0.5))
    return rig.cmd.copy()


def _excess_command(rig):
    """A torque command beyond the rig's limit (100 N m by default): clamped and applied, or
    the rig vents and latches."""
    from rehab_ilc.realtime import packets

    rig._command(packets.CommandPacket(1, 0.0, packets.M_TORQUE, 1, 0, (500.0, 0.0, 0.0, 0.0)), time.monotonic())
    return [rig.state_flags, rig.active]


def _limits(rig):
    """The rig's own limits checked on a reading of q = (2, -2) rad, q' = (5, 0) rad/s and a
    contact force of (100, 0) N on the raw channel its limits read."""
    rig.arm.meas[6:12] = [2.0, -2.0, 5.0, 0.0, 100.0, 0.0]
    rig._check_limits()
    return [rig.state_flags]


def _session_limits(rig):
    """A bound session whose limits are a therapist's (joint 1 within +-0.6 rad, 12 rad/s,
    25 N) checked on a reading of q = (0.65, 0.5) rad, q' = (13, 0) rad/s, F = (28, 0) N: past
    them, not past the rig's margins beyond them (by default)."""
    from rehab_ilc.realtime import packets
    from rehab_ilc.realtime.rig import _Session

    s = _Session(
        1,
        None,
        ("127.0.0.1", 9),
        packets.H_SESSION,
        time.monotonic(),
        rig.session_limits(packets.SessionLimits((-0.6, 0.0), (0.6, 1.2), 12.0, 25.0)),
    )
    s.bound = True
    rig.session = s
    rig.arm.meas[6:12] = [0.65, 0.5, 13.0, 0.0, 28.0, 0.0]  # the raw channel its limits read
    rig._check_limits()
    return [rig.state_flags]


def _sensor_noise(rig):
    """The rig's first measurement: its sensor noise is drawn from realtime.seed."""
    rig._sense_and_send(time.monotonic())
    return rig.arm.meas.copy()


def _silent_session(rig):
    """A controller silent for 5 s holds the rig; a second one says hello: does the first keep
    it (1) or is its session ended and the newcomer welcomed (0)?"""
    from rehab_ilc.realtime import link, packets
    from rehab_ilc.realtime.rig import _Session

    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    try:
        addr = peer.getsockname()
        now = time.monotonic()
        old = _Session(1, None, addr, packets.H_SESSION, now - 5.0, rig.own_limits)
        old.bound = True
        rig.session = old
        data = packets.encode_hello(
            rig.key, now, packets.H_SESSION, os.urandom(packets.NONCE_SIZE), link.describe(rig.cfg)
        )
        header, _ = packets.header(data)
        rig._hello(header, data, addr, now)
        return [rig.session is old]
    finally:
        peer.close()


RUNNERS = {
    "simulate": lambda cfg: SimpleNamespace(result=simulate(cfg)),
    # the loop without a clock, the plant reset to simulate's initial state every trial
    "loop": lambda cfg: _loop(cfg, SimulatedDevice(cfg), home=False),
    # the loop without a clock against one continuous plant: homing, rests, run-downs, run-ups
    "continuous": lambda cfg: _loop(cfg, SimulatedDevice(cfg, reset_each_trial=False)),
    "paused": lambda cfg: _loop(cfg, PausingDevice(cfg, _pauses(cfg))),
    "frozen": lambda cfg: _loop(cfg, FreezingDevice(cfg), home=False),
    "slow-link": lambda cfg: _loop(cfg, SlowLinkDevice(cfg), home=False),
    "rig-torque": lambda cfg: _rig(cfg, _clamp_torque),
    "rig-pressure": lambda cfg: _rig(cfg, _clamp_pressure),
    "rig-excess": lambda cfg: _rig(cfg, _excess_command),
    "rig-limits": lambda cfg: _rig(cfg, _limits),
    "rig-session-limits": lambda cfg: _rig(cfg, _session_limits),
    "rig-noise": lambda cfg: _rig(cfg, _sensor_noise),
    "rig-silent": lambda cfg: _rig(cfg, _silent_session),
}


@dataclass(frozen=True)
class Scenario:
    preset: str
    overrides: tuple[str, ...] = ()
    run: str = "simulate"


SHORT = ("simulation.iterations=2", "simulation.dt=1e-3")
# the loop's rests cut short (no clock: a rest is only cycles); the trial itself as simulated
LOOP = ("simulation.iterations=2", "realtime.rest=0.005", "realtime.run_up=0", "realtime.run_down=0")
# against a continuous plant: homing (shortened), then the rests with their run-down and run-up
# as configured by default (shorter ones push the cuff past the force limit)
CONTINUOUS = ("simulation.iterations=2", "realtime.home_time=0.5")
SPLINE = "trajectory.via_points=[[0,0.5],[0.6,1.0],[0.2,1.4],[-0.3,0.9]]"

SCENARIOS = {
    "robust": Scenario("robust", SHORT),
    # at the paper's 0.1 ms: the stability check refuses its sign law at 1 ms
    "paper": Scenario("paper", ("simulation.iterations=2",)),
    # the Gustafsson edges take trajectories that do not end where they start
    "gust": Scenario("robust", SHORT + ("controller.q_filter_edges='gust'",)),
    "reach": Scenario("robust", SHORT + ("controller.q_filter_edges='gust'", "trajectory.kind='minimum_jerk'")),
    "spline": Scenario(
        "robust", SHORT + ("controller.q_filter_edges='gust'", "trajectory.kind='periodic_spline'", SPLINE)
    ),
    "scalar-gains": Scenario("robust", SHORT + ("controller.gamma=0.5", "controller.theta_bound=1.0")),
    "between-trials": Scenario("robust", SHORT + ("controller.theta_update='between_trials'",)),
    "tight-box": Scenario("robust", SHORT + ("controller.theta_bound=0.2",)),
    "pid-ilc": Scenario("paper", SHORT + ("controller.kind='pid_ilc'",)),
    "pid": Scenario("paper", SHORT + ("controller.kind='pid'", "controller.kp=[300,300]", "controller.kd=[10,10]")),
    "repeating": Scenario("robust", SHORT + ("disturbance.repeating_amplitude=[0.3,0.3]",)),
    "nonrepeating": Scenario("robust", SHORT + ("disturbance.nonrepeating_std=[0.3,0.3]",)),
    "impedance": Scenario("impedance", SHORT),
    "voluntary": Scenario("impedance", SHORT + ("patient.voluntary_amplitude=[1.0,0.5]",)),
    "pulse": Scenario(
        "impedance",
        SHORT + ("patient.pulse_start=0.3", "patient.pulse_duration=0.2", "patient.pulse_torque=[1.0,-0.5]"),
    ),
    "force-target": Scenario("impedance", SHORT + ("impedance.f_d_amplitude=[5.0,3.0]",)),
    # a force limit the trials come near: the controller yields above 0.9 x 25 N
    "yielding": Scenario("impedance", SHORT + ("safety.max_contact_force=25",)),
    # a cuff stiff enough that how finely the plant is integrated shows in its force
    "stiff-cuff": Scenario("impedance", SHORT + ("contact.stiffness=5e4",)),
    # the muscle scenarios with a force limit out of reach: a perturbed valve that pushes the cuff
    # past 40 N does not cut its trial short, and its pressures are compared whole
    "pam": Scenario("impedance-pam", SHORT + ("safety.max_contact_force=1000",)),
    # the stability check refuses the valves' 90 ms lag uncompensated at any gain, and the first
    # trial then tracks worse than the preset's 3 rad allow; whether the loop is stable is the
    # check's business (tests/control/test_stability.py), here whether the key reaches the valves
    "pam-unchecked": Scenario(
        "impedance-pam",
        SHORT + ("safety.max_contact_force=1000", "simulation.max_error=10", "simulation.stability_check='off'"),
    ),
    "tondu-lopez": Scenario(
        "impedance-pam", SHORT + ("safety.max_contact_force=1000", "actuator.muscle='tondu_lopez'")
    ),
    "loop": Scenario("impedance", LOOP, "loop"),
    # IMU angles instead of the encoders (whose noise is off): one trial through the loop
    "imu": Scenario(
        "robust",
        SHORT
        + tuple(f"noise.{k}=0" for k in ("position_quantum", "velocity_std"))
        + ("imu.enabled=true", "simulation.iterations=1"),
        "loop",
    ),
    "loop-pam": Scenario("impedance-pam", LOOP, "loop"),
    # a force limit the first trial reaches through the loop: a protective stop (hold)
    "loop-force-stop": Scenario("impedance", LOOP + ("safety.max_contact_force=15",), "loop"),
    # a patient who pushes on against the stop's hold (up to 25 N m): the force rises while held
    "loop-hold-push": Scenario(
        "impedance",
        LOOP
        + (
            "safety.max_contact_force=20",
            "patient.voluntary_amplitude=[25.0,15.0]",
            "patient.voluntary_frequency=0.5",
        ),
        "loop",
    ),
    "continuous": Scenario("impedance", CONTINUOUS, "continuous"),
    "paused": Scenario("impedance", CONTINUOUS, "paused"),
    "frozen": Scenario("impedance", LOOP, "frozen"),
    "slow-link": Scenario("impedance", LOOP, "slow-link"),
    "rig": Scenario("impedance", (), "rig-torque"),
    "rig-pam": Scenario("impedance-pam", (), "rig-pressure"),
    "rig-excess": Scenario("impedance", (), "rig-excess"),
    "rig-limits": Scenario("impedance", (), "rig-limits"),
    "rig-session-limits": Scenario("impedance", (), "rig-session-limits"),
    "rig-noise": Scenario("impedance", (), "rig-noise"),
    "rig-silent": Scenario("impedance", (), "rig-silent"),
}


def run(name: str, extra: tuple[str, ...] = ()):
    s = SCENARIOS[name]
    return RUNNERS[s.run](load_config(preset=s.preset, overrides=[*s.overrides, *extra]))


@functools.cache
def base(name: str):
    """The scenario's unperturbed run, shared by its cases."""
    return run(name)


# ---- what is compared ------------------------------------------------------------------------
def per_trial(metric: str):
    def quantity(o):
        return np.array([it[metric] for it in o.result.iterations], dtype=float).ravel()

    quantity.__name__ = metric
    return quantity


rms_error = per_trial("rms_error")


def loop_rms_error(o):
    """The loop's tracking error per trial, of a session the supervisor never stopped (a stop
    changes the numbers too, but that is not the key acting)."""
    rt = o.result.realtime
    assert rt["supervisor"] == "running", f"the supervisor stopped the loop: {rt['stop_reason']}"
    return rms_error(o)


def contact_force(o):
    """The true cuff force, RMS and peak per axis, per trial."""
    return np.concatenate([per_trial("rms_contact_force")(o), per_trial("max_contact_force")(o)])


def measured_angles(o):
    """The joint angles the law measured over the last trial."""
    return o.result.trials[-1].q_meas


def measured_velocities(o):
    """The joint velocities the law measured over the last trial."""
    return o.result.trials[-1].qd_meas


def true_force(o):
    """The true cuff force over the last trial."""
    return o.result.trials[-1].force


def measured_force(o):
    """The force sensor's reading over the last trial."""
    return o.result.trials[-1].force_meas


def pressures(o):
    """The four muscle groups' pressures over the last trial."""
    return o.result.trials[-1].pressure


def trajectory(o):
    """The desired motion the session tracked, angles and velocities."""
    return np.stack([o.result.trajectory.q, o.result.trajectory.qd])


def trial_length(o):
    """The desired motion's last sample time (s)."""
    return o.result.trajectory.t[-1]


def trials_run(o):
    return len(o.result.iterations)


def divergence(o):
    return [o.result.diverged, len(o.result.iterations)]


def yielding(o):
    """How long the controller yielded to the force limit, and the contact force it left."""
    samples = sum(e["samples"] for e in o.result.events if e["event"] == "force_limit_yield")
    return np.concatenate([[samples], contact_force(o)])


def arm_at_end(o):
    """The simulated arm's state when the loop ended (after the protective stop's hold or vent)."""
    return o.device.arm.x[0:4].copy()


def stop_by(limit: str):
    """The cycle of the supervisor's protective stop whose reason names ``limit`` (-1: none)."""

    def quantity(o):
        cycles = [e["cycle"] for e in o.result.events if e["event"] == "protective_stop" and limit in e["detail"]]
        return cycles[0] if cycles else -1

    quantity.__name__ = f"stop by {limit}"
    return quantity


def hold_vented(o):
    """The cycle in which a protective stop's hold turned into a vent (-1: it held)."""
    cycles = [e["cycle"] for e in o.result.events if e["event"] == "hold_vented"]
    return cycles[0] if cycles else -1


def probe(o):
    """What the rig did with the probe's command or reading."""
    return o.probe


# (key, scenario, the value it is perturbed to, the quantity compared)
CASES = [
    # [arm]: the plant and the law's model
    ("arm.masses", "robust", "[1.2,1.0]", rms_error),
    ("arm.lengths", "robust", "[0.55,0.5]", rms_error),
    ("arm.com", "robust", "[0.2,0.25]", rms_error),
    ("arm.inertias", "robust", "[0.12,0.1]", rms_error),
    ("arm.gravity", "robust", "9.0", rms_error),
    # [trajectory]: the desired motion itself
    ("trajectory.kind", "gust", "'minimum_jerk'", trajectory),
    ("trajectory.duration", "gust", "2.0", trial_length),
    ("trajectory.amplitude", "gust", "[0.9,1.0]", trajectory),
    ("trajectory.frequency", "gust", "0.5", trajectory),
    ("trajectory.phase", "gust", "[0.1,1.5707963267948966]", trajectory),
    ("trajectory.offset", "gust", "[0.1,0.0]", trajectory),
    ("trajectory.start", "reach", "[0.1,0.5]", trajectory),
    ("trajectory.goal", "reach", "[0.8,1.0]", trajectory),
    ("trajectory.via_points", "spline", "[[0,0.5],[0.6,1.0],[0.2,1.2],[-0.3,0.9]]", trajectory),
    # [controller]: the law, its learning and the Q-filter
    ("controller.kind", "robust", "'pd'", rms_error),
    ("controller.kp", "robust", "[9,8]", rms_error),
    ("controller.kd", "robust", "[8,9]", rms_error),
    ("controller.ki", "pid", "[5,5]", rms_error),
    ("controller.gamma", "robust", "[9,10,0.5,0.5,1]", rms_error),
    ("controller.switching", "paper", "'sat'", rms_error),
    ("controller.eps", "robust", "0.06", rms_error),
    ("controller.regressor", "scalar-gains", "'gravity'", rms_error),
    ("controller.forgetting", "robust", "0.01", rms_error),
    ("controller.theta_update", "robust", "'between_trials'", rms_error),
    ("controller.learning_shift", "between-trials", "0.01", rms_error),
    ("controller.regressor_state", "robust", "'reference'", rms_error),
    ("controller.projection", "tight-box", "false", rms_error),
    ("controller.theta_bound", "robust", "[60,60,40,10,0.5]", rms_error),
    ("controller.l_p", "pid-ilc", "[10,10]", rms_error),
    ("controller.l_i", "pid-ilc", "[5,5]", rms_error),
    ("controller.l_d", "pid-ilc", "[3,3]", rms_error),
    ("controller.lookahead", "pid-ilc", "false", rms_error),
    ("controller.q_filter_cutoff", "robust", "10.0", rms_error),
    ("controller.q_filter_order", "robust", "1", rms_error),
    ("controller.q_filter_edges", "robust", "'gust'", rms_error),
    # [simulation]
    ("simulation.dt", "robust", "5e-4", rms_error),
    ("simulation.substeps", "stiff-cuff", "2", true_force),
    ("simulation.iterations", "robust", "3", trials_run),
    ("simulation.initial_error", "robust", "[0.01,0]", rms_error),
    ("simulation.initial_velocity_error", "robust", "[0,0.1]", rms_error),
    ("simulation.max_error", "robust", "0.05", divergence),
    # [noise]: what the law measures
    ("noise.position_std", "robust", "1e-3", measured_angles),
    ("noise.position_quantum", "robust", "1e-3", measured_angles),
    ("noise.velocity_std", "robust", "0.01", measured_velocities),
    ("noise.velocity_quantum", "robust", "1e-2", measured_velocities),
    ("noise.seed", "robust", "5", measured_velocities),
    # [imu]: what the law measures when the IMUs measure the angles
    ("imu.enabled", "imu", "false", measured_angles),
    ("imu.sample_rate", "imu", "500", measured_angles),
    ("imu.mount", "imu", "[0.1,0.4]", measured_angles),
    ("imu.gyro_noise", "imu", "1e-3", measured_velocities),
    ("imu.gyro_bias", "imu", "0.01", measured_velocities),
    ("imu.gyro_bias_walk", "imu", "1e-3", measured_velocities),
    ("imu.accel_noise", "imu", "0.05", measured_angles),
    ("imu.gain", "imu", "2.0", measured_angles),
    ("imu.acceleration_rejection", "imu", "0.001", measured_angles),
    ("imu.settle_time", "imu", "0.1", measured_angles),
    ("imu.seed", "imu", "3", measured_velocities),
    # [disturbance]
    ("disturbance.repeating_amplitude", "robust", "[0.3,0.1]", rms_error),
    ("disturbance.repeating_frequency", "repeating", "2.0", rms_error),
    ("disturbance.repeating_phase", "repeating", "[1.0,0.0]", rms_error),
    ("disturbance.repeating_offset", "robust", "[0.3,0.1]", rms_error),
    ("disturbance.nonrepeating_std", "robust", "[0.1,0.1]", rms_error),
    ("disturbance.nonrepeating_cutoff", "nonrepeating", "5.0", rms_error),
    # [patient]: the limb the cuff carries, felt in the contact force
    ("patient.enabled", "robust", "true", rms_error),
    ("patient.masses", "impedance", "[0.8,0.4]", contact_force),
    ("patient.com", "impedance", "[0.15,0.2]", contact_force),
    ("patient.inertias", "impedance", "[0.01,0.004]", contact_force),
    ("patient.gravity", "impedance", "9.8", contact_force),
    ("patient.stiffness", "impedance", "[8.0,4.0]", contact_force),
    ("patient.damping", "impedance", "[1.0,1.0]", contact_force),
    ("patient.rest_posture", "impedance", "[0.3,0.5]", contact_force),
    ("patient.spasticity_gain", "impedance", "2.0", contact_force),
    ("patient.spasticity_threshold", "impedance", "2.0", contact_force),
    ("patient.voluntary_amplitude", "impedance", "[1.0,0.5]", contact_force),
    ("patient.voluntary_frequency", "voluntary", "2.0", contact_force),
    ("patient.voluntary_phase", "voluntary", "[1.0,0.0]", contact_force),
    ("patient.pulse_start", "pulse", "0.5", contact_force),
    ("patient.pulse_duration", "pulse", "0.1", contact_force),
    ("patient.pulse_torque", "pulse", "[2.0,-0.5]", contact_force),
    # in the force, not in the reported stiffness factor (the drawn number itself: it would move
    # under a plant that never got it)
    ("patient.variation", "impedance", "'drift'", contact_force),
    ("patient.variation_fraction", "impedance", "0.2", contact_force),
    # [contact]: the cuff, the strap and the force sensor
    ("contact.stiffness", "impedance", "1500.0", contact_force),
    ("contact.damping", "impedance", "30.0", contact_force),
    ("contact.strap_stiffness", "impedance", "100.0", contact_force),
    ("contact.strap_damping", "impedance", "5.0", contact_force),
    ("contact.sensor_std", "impedance", "0.5", measured_force),
    ("contact.sensor_offset", "impedance", "[1.0,0.0]", measured_force),
    ("contact.sensor_cutoff", "impedance", "0", measured_force),  # 0: the raw sensor, no filter
    # [actuator]: the muscles' pressures
    ("actuator.kind", "pam", "'ideal'", pressures),
    ("actuator.muscle", "pam", "'tondu_lopez'", pressures),
    ("actuator.moment_arm", "pam", "[0.5,0.58]", pressures),
    ("actuator.muscles_per_side", "pam", "[1,1]", pressures),
    ("actuator.contraction", "pam", "0.1", pressures),
    ("actuator.contraction_per_rad", "tondu-lopez", "0.15", pressures),
    ("actuator.mid_posture", "tondu-lopez", "[0.2,0.0]", pressures),
    ("actuator.max_contraction", "tondu-lopez", "0.3", pressures),
    ("actuator.max_pressure", "pam", "2.0", pressures),
    ("actuator.lag", "pam", "0.08", pressures),
    ("actuator.dead_time", "pam", "0.02", pressures),
    ("actuator.antagonist", "pam", "'vent'", pressures),
    ("actuator.lag_compensation", "pam-unchecked", "false", pressures),
    ("actuator.compensation_filter", "pam-unchecked", "0.02", pressures),
    # [impedance]: the target impedance and F_d, in the contact force (the impedance residual is
    # defined by M_d, C_d and S_d themselves: it would move with them under a law that ignored them)
    ("impedance.m_d", "impedance", "[0.2,0.1]", contact_force),
    ("impedance.c_d", "impedance", "[25.0,20.0]", contact_force),
    ("impedance.s_d", "impedance", "[120.0,100.0]", contact_force),
    ("impedance.f_d_offset", "impedance", "[2.0,0.0]", contact_force),
    ("impedance.f_d_amplitude", "impedance", "[5.0,0.0]", contact_force),
    ("impedance.f_d_frequency", "force-target", "2.0", contact_force),
    ("impedance.f_d_phase", "force-target", "[1.0,0.0]", contact_force),
    ("impedance.force_feedforward", "impedance", "false", contact_force),
    # [safety]: the simulated yielding, and the real-time supervisor
    ("safety.max_contact_force", "yielding", "28", yielding),
    ("safety.yield_fraction", "yielding", "0.7", yielding),
    ("safety.yield_scale", "yielding", "0.2", yielding),
    ("safety.joint_min", "loop", "[-0.5,-2.5]", stop_by("safety.joint_min/joint_max")),
    ("safety.joint_max", "loop", "[0.5,2.5]", stop_by("safety.joint_min/joint_max")),
    ("safety.max_velocity", "loop", "4.0", stop_by("safety.max_velocity")),
    ("safety.max_pressure", "loop-pam", "2.0", stop_by("safety.max_pressure")),
    ("safety.force_stop", "loop-force-stop", "'vent'", arm_at_end),
    ("safety.hold_force_margin", "loop-hold-push", "2.0", hold_vented),
    ("safety.stale_cycles", "frozen", "5", stop_by("stale")),
    ("safety.max_round_trip", "slow-link", "0.01", stop_by("safety.max_round_trip")),
    ("safety.max_skipped_samples", "paused", "5", stop_by("safety.max_skipped_samples")),
    # [realtime]: the loop between and around the trials, against a continuous plant
    ("realtime.rest", "continuous", "1.2", loop_rms_error),
    ("realtime.run_up", "continuous", "0.5", loop_rms_error),
    ("realtime.run_down", "continuous", "0", loop_rms_error),  # 0: the hold stops the arm at once
    ("realtime.home_time", "continuous", "0.3", loop_rms_error),
    ("realtime.hold_kp", "continuous", "[250,250]", loop_rms_error),
    ("realtime.hold_kd", "continuous", "[20,20]", loop_rms_error),
    ("realtime.hold_ki", "continuous", "[150,150]", loop_rms_error),
    ("realtime.hold_force_compensation", "continuous", "false", loop_rms_error),
    ("realtime.late_policy", "paused", "'skip'", loop_rms_error),
    ("realtime.max_late_samples", "paused", "0", loop_rms_error),
    ("realtime.late_settle", "paused", "0.1", loop_rms_error),
    ("realtime.seed", "rig-noise", "3", probe),
    # [rig]: the rig server's own limits, in process
    ("rig.max_torque", "rig", "[5,5]", probe),
    ("rig.max_pressure", "rig-pam", "4.0", probe),
    ("rig.on_excess", "rig-excess", "'vent'", probe),
    ("rig.joint_min", "rig-limits", "[-3.0,-1.5]", probe),
    ("rig.joint_max", "rig-limits", "[1.5,3.0]", probe),
    ("rig.max_velocity", "rig-limits", "4.0", probe),
    ("rig.max_contact_force", "rig-limits", "80.0", probe),
    ("rig.limit_margin", "rig-session-limits", "0.0", probe),
    ("rig.velocity_margin", "rig-session-limits", "0.5", probe),
    ("rig.force_margin", "rig-session-limits", "1.0", probe),
    ("rig.session_timeout", "rig-silent", "10.0", probe),
]

# the NI-DAQmx card's channel map: how the real-time device reaches the arm, not the simulation
DAQ_WIRING = "the NI-DAQmx card's wiring, read by the DAQ device and its twin only: tests/realtime/test_daq.py"
CANOPEN_WIRING = (
    "the CANopen drives' wiring, read by the CANopen device and its twin only: tests/realtime/test_canopen.py"
)

# keys that change no result, each with why, and where what they do is tested instead
EXEMPT = {
    "preset": "a label: the name of the preset the values came from, not a value",
    "simulation.stability_check": "refuses, warns or stays silent before a session, never changes one: "
    "test_stability_check_refuses_warns_or_stays_silent",
    "simulation.keep_trials": "changes which trials keep their time series, not the result: "
    "test_keep_trials_changes_what_is_kept_not_the_result",
    "simulation.max_memory": "a budget: refuses a session that would not fit, never changes one: "
    "tests/simulation/test_memory.py",
    **{
        f"calibration.{k}": "the therapy's calibration phases only (their PID position loop): checked before a "
        "session and handed to its blocks, tests/therapy/test_runner.py::"
        "test_the_calibration_loop_is_checked_before_a_session_starts; run on the muscle arm through the DAQ "
        "twin, tests/therapy/test_rig_protocol.py"
        for k in ("kp", "ki", "kd")
    },
    "realtime.spin": "timing only: how the wait for a deadline ends (busy-wait), with a clock; no number depends on it",
    "realtime.priority": "timing only: the scheduling class the loop runs in (tests/realtime/test_clock.py)",
    "realtime.preflight": "timing only: an empty loop before the session, with a clock, reported: tests/realtime/"
    "test_loop.py::test_a_trial_that_could_not_run_on_time_is_not_learned_from",
    "realtime.watchdog": "the rig server's, on its wall clock: tests/realtime/test_rig.py::"
    "test_killing_the_controller_makes_the_rig_vent_within_its_watchdog",
    "realtime.lsl": "outlets of what the loop does, not the loop: "
    "tests/realtime/test_loop.py::test_lsl_streams_carry_every_cycle",
    "realtime.lsl_name": "the outlets' name: tests/realtime/test_loop.py::test_lsl_streams_carry_every_cycle",
    "device.daq.device": DAQ_WIRING,
    "device.daq.watchdog": DAQ_WIRING,
    "device.daq.valves.channels": DAQ_WIRING,
    "device.daq.valves.range": DAQ_WIRING,
    "device.daq.valves.bar_per_volt": DAQ_WIRING,
    "device.daq.valves.offset": DAQ_WIRING,
    "device.daq.valves.vent": DAQ_WIRING,
    "device.daq.pressure.channels": DAQ_WIRING,
    "device.daq.pressure.range": DAQ_WIRING,
    "device.daq.pressure.bar_per_volt": DAQ_WIRING,
    "device.daq.pressure.offset": DAQ_WIRING,
    "device.daq.force.channels": DAQ_WIRING,
    "device.daq.force.range": DAQ_WIRING,
    "device.daq.force.calibration": DAQ_WIRING,
    "device.daq.force.offset": DAQ_WIRING,
    "device.daq.angles.channels": DAQ_WIRING,
    "device.daq.angles.range": DAQ_WIRING,
    "device.daq.angles.per_volt": DAQ_WIRING,
    "device.daq.angles.offset": DAQ_WIRING,
    "device.daq.velocities.channels": DAQ_WIRING,
    "device.daq.velocities.range": DAQ_WIRING,
    "device.daq.velocities.per_volt": DAQ_WIRING,
    "device.daq.velocities.offset": DAQ_WIRING,
    **{
        f"device.canopen.{k}": CANOPEN_WIRING
        for k in ("nodes", "master", "counts_per_rad", "velocity_per_rad_s", "rated_torque")
    },
    "device.canopen.heartbeat": CANOPEN_WIRING,
    "device.canopen.heartbeat_timeout": CANOPEN_WIRING,
}


def test_every_key_is_covered_or_exempt():
    keys = config_keys()
    covered = [c[0] for c in CASES]
    assert len(covered) == len(set(covered)), "a key with two cases: give it one"
    assert not set(covered) & set(EXEMPT), f"both covered and exempt: {sorted(set(covered) & set(EXEMPT))}"
    unknown = (set(covered) | set(EXEMPT)) - set(keys)
    assert not unknown, f"not keys of Config (renamed or removed?): {sorted(unknown)}"
    missing = [k for k in keys if k not in covered and k not in EXEMPT]
    assert not missing, f"keys no test shows to matter: add a case or an exemption with its reason: {missing}"


@pytest.mark.parametrize("key, scenario, value, quantity", CASES, ids=[c[0] for c in CASES])
def test_key_changes_what_it_configures(key, scenario, value, quantity):
    before = base(scenario)
    after = run(scenario, (f"{key}={value}",))
    s = SCENARIOS[scenario]
    assert_changes(
        quantity(before),
        quantity(after),
        f"{key}={value} on {s.preset} + {list(s.overrides)} ({s.run}), compared on {quantity.__name__}",
    )


def test_assert_changes_takes_rounding_for_no_change():
    assert_changes([1.0, 2.0], [1.0, 2.0 + 1e-5], "a change of 5e-6")
    for b in ([1.0, 2.0], [1.0, 2.0 + 1e-9], [1.0 + 1e-12, 2.0]):
        with pytest.raises(AssertionError, match="needs > 1e-06"):
            assert_changes([1.0, 2.0], b, "rounding")
    with pytest.raises(AssertionError):
        assert_changes([0.0], [0.0], "zeros")


def test_keep_trials_changes_what_is_kept_not_the_result():
    kept = {}
    for keep in ("'all'", "'none'", "'ends'", "2"):
        r = run("robust", ("simulation.iterations=5", f"simulation.keep_trials={keep}"))
        kept[keep] = ([t.k for t in r.result.trials], r.result.iterations)
    assert [k for k, _ in kept.values()] == [[1, 2, 3, 4, 5], [], [1, 5], [1, 2, 4, 5]]
    metrics = [m for _, m in kept.values()]
    assert all(m == metrics[0] for m in metrics)


def test_stability_check_refuses_warns_or_stays_silent():
    """The faithful sign law at 1 ms, which the check says the loop cannot carry."""
    from rehab_ilc.control.stability import StabilityError

    over = ("simulation.iterations=1", "simulation.dt=1e-3", "trajectory.duration=0.2")
    cfg = lambda check: load_config(preset="paper", overrides=[*over, f"simulation.stability_check='{check}'"])
    with pytest.raises(StabilityError):
        simulate(cfg("error"))
    with pytest.warns(RuntimeWarning):
        simulate(cfg("warn"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        simulate(cfg("off"))
