"""The real-time loop against the in-process SimulatedDevice (cycles back to back, no clock):
it is the simulation, sample for sample; the supervisor acts within the cycle; what is
recorded survives and reopens with the simulation's tools."""

import json

import numpy as np
import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.realtime.device import M_TORQUE, M_VENT, SimulatedDevice
from rehab_ilc.realtime.loop import RealtimeError, RealtimeSession, check_realtime_config
from rehab_ilc.realtime.recording import load_cycles, recover
from rehab_ilc.simulation.session import simulate

FAST = ["simulation.iterations=3", "realtime.rest=0.005", "realtime.run_up=0", "realtime.run_down=0"]


def run(cfg, device=None, **kw):
    return RealtimeSession(cfg, device or SimulatedDevice(cfg), realtime=False, home=False, **kw).run()


@pytest.mark.parametrize("preset", ["impedance", "robust", "impedance-pam"])
def test_loop_reproduces_simulate_per_trial(preset):
    """The same seed gives simulate's per-trial metrics, bit for bit, and the same logs."""
    cfg = load_config(preset=preset, overrides=FAST + ["simulation.keep_trials='all'"])
    alone, loop = simulate(cfg), run(cfg)
    assert loop.iterations == alone.iterations
    for a, b in zip(alone.trials, loop.trials, strict=False):
        # one exception: the simulation writes the valves' settled pressures into row 0 after the
        # first command (it starts them settled); the loop logs row 0 as measured, before it
        a.x[0, 8:12] = b.x[0, 8:12]
        for name in ("x", "theta", "e_meas", "force_meas", "tau_cmd", "qdd", "force"):
            np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
    assert loop.realtime["metrics_from"].startswith("true state")


class SpikeDevice(SimulatedDevice):
    """A force sensor that reads 50 N once, at its ``at``-th read."""

    def __init__(self, cfg, at):
        super().__init__(cfg)
        self.at, self.reads = at, 0

    def read(self):
        m = super().read()
        if self.reads == self.at:
            m.force = np.array([50.0, 0.0])
        self.reads += 1
        return m


@pytest.mark.parametrize("action", ["hold", "vent"])
def test_force_spike_stops_within_the_cycle(tmp_path, action):
    cfg = load_config(preset="impedance", overrides=FAST + [f'safety.force_stop="{action}"'])
    n = 1001 + 5  # trial 1 and its rest: the spike comes in trial 2, sample 300
    spike = n + 300
    # (the loop reads once before its first cycle: the posture it homes from)
    result = run(cfg, SpikeDevice(cfg, spike + 1), out_dir=tmp_path, stop_hold=0.02)
    stops = [e for e in result.events if e["event"] == "protective_stop"]
    assert len(stops) == 1 and stops[0]["cycle"] == spike and stops[0]["trial"] == 2 and stops[0]["sample"] == 300
    assert "contact force 50 N" in stops[0]["detail"] and stops[0]["action"] == action
    c = load_cycles(tmp_path / "cycles.bin")
    row = int(np.flatnonzero(c["cycle"] == spike)[0])
    law_before = c["cmd1"][row - 1]
    # the spike's own cycle already sends the stop's command; nothing after it is the law's
    after = c["cmd_mode"][row:]
    if action == "vent":
        assert np.all(after == M_VENT)
    else:
        assert after[0] == M_TORQUE and c["cmd1"][row] != law_before
    assert np.all(c["supervisor"][row:] == 1)
    # trial 1 complete and learned from, trial 2 kept as far as it went
    assert [it["k"] for it in result.iterations] == [1]
    assert [t.k for t in result.trials][-1] == 2 and not result.trials[-1].completed
    assert np.isnan(result.trials[-1].x[301:, 0]).all() and np.isfinite(result.trials[-1].x[:300, 0]).all()


class TruthDevice(SimulatedDevice):
    """The simulated device, keeping the peaks of its true state over every read: contact force
    (N), elbow angle (rad), joint speed (rad/s)."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.force = self.elbow = self.speed = 0.0

    def read(self):
        m = super().read()
        x, f = m.truth[0:4], m.truth[12:14]
        self.force = max(self.force, float(np.hypot(f[0], f[1])))
        self.elbow = max(self.elbow, float(x[1]))
        self.speed = max(self.speed, float(np.max(np.abs(x[2:4]))))
        return m


def _past_validation(cfg, section, **values):
    """``cfg`` with ``values`` in ``section`` set past validation (which refuses them)."""
    return cfg.model_copy(update={section: getattr(cfg, section).model_copy(update=values)})


def test_a_slow_force_filter_does_not_hide_the_limit_from_the_supervisor():
    """A 1 Hz force filter reads a third of the true force; the supervisor checks the device's
    unfiltered channel too: it vents where that passes 20 N, naming the raw channel, and the
    true force stays at most 1 N above the limit."""
    cfg = load_config(preset="impedance", overrides=FAST + ["safety.max_contact_force=20", "safety.force_stop='vent'"])
    cfg = _past_validation(cfg, "contact", sensor_cutoff=1.0)
    dev = TruthDevice(cfg)
    result = run(cfg, dev, stop_hold=0.5)
    stops = [e for e in result.events if e["event"] == "protective_stop"]
    assert len(stops) == 1 and "(raw channel) above safety.max_contact_force = 20" in stops[0]["detail"]
    assert dev.force <= 20.0 + 1.0


def test_a_hold_against_a_pushing_patient_vents_before_the_force_passes_the_limit_and_its_margin():
    """force_stop "hold" at 20 N, safety.hold_force_margin 2 N, a patient pushing with up to
    25 N m: the hold turns into a vent (the arm on its brakes) where the force passes 22 N, and
    the true force stays at most 1 N above that (sensor noise, one period's rise)."""
    cfg = load_config(
        preset="impedance",
        overrides=FAST
        + [
            "safety.max_contact_force=20",
            "safety.hold_force_margin=2",
            "patient.voluntary_amplitude=[25.0,15.0]",
            "patient.voluntary_frequency=0.5",
        ],
    )
    dev = TruthDevice(cfg)
    result = run(cfg, dev, stop_hold=1.0)
    events = [e["event"] for e in result.events if e["event"] in ("protective_stop", "hold_vented")]
    assert events == ["protective_stop", "hold_vented"]
    assert dev.force <= 20.0 + 2.0 + 1.0


@pytest.mark.parametrize(
    "section, values, limits, peak, bound, reason",
    [
        # a 4 rad angle quantum reads the elbow as 0 rad: the session stops on the raw channel
        # (its contact force, the first limit it passes), the elbow within its limit
        (
            "noise",
            {"position_quantum": 4.0},
            ["safety.joint_max=[2.5,1.1]"],
            "elbow",
            1.1 + 0.03,
            "N (raw channel) above safety.max_contact_force",
        ),
        # the force limit out of reach, and an elbow limit the exercise keeps clear of (1.01 rad
        # at most with exact angles) but the arm, steered by angles read as 0, passes (1.07):
        # the raw joint check is the one that stops, and the hold brings the elbow to rest
        # within 0.05 rad of the limit (its stopping distance from the speed it had; measured 0.042)
        (
            "noise",
            {"position_quantum": 4.0},
            ["safety.joint_max=[2.5,1.04]", "safety.max_contact_force=1000"],
            "elbow",
            1.04 + 0.05,
            "joint 2 angle",
        ),
        # a 30 rad/s velocity quantum reads every speed below 15 rad/s as 0
        ("noise", {"velocity_quantum": 30.0}, ["safety.max_velocity=8"], "speed", 8.0 + 0.5, "rad/s (raw channel)"),
    ],
)
def test_a_coarse_quantum_does_not_hide_a_joint_or_velocity_limit(section, values, limits, peak, bound, reason):
    """The supervisor stops once, on the raw channel (the reason names it and the limit), and
    the true elbow angle (speed) stays within the stated margin of its limit: 0.03 rad where
    another limit stops the arm first, 0.05 rad where the joint's own stop must bring it to
    rest, 0.5 rad/s (a period's motion, the sensor noise)."""
    cfg = _past_validation(load_config(preset="impedance", overrides=FAST + limits), section, **values)
    dev = TruthDevice(cfg)
    result = run(cfg, dev, stop_hold=0.5)
    assert getattr(dev, peak) <= bound
    stops = [e for e in result.events if e["event"] == "protective_stop"]
    assert len(stops) == 1 and reason in stops[0]["detail"] and "(raw channel)" in stops[0]["detail"], stops


def test_estop_request_vents_and_keeps_the_finished_trials(tmp_path):
    cfg = load_config(preset="impedance", overrides=FAST)
    dev = SimulatedDevice(cfg)
    session = RealtimeSession(cfg, dev, realtime=False, home=False, out_dir=tmp_path, stop_hold=0.01)
    session.progress = lambda k, m: session.supervisor.request_estop("test") if k == 1 else None
    result = session.run()
    assert result.realtime["supervisor"] == "stopped" and "emergency stop (test)" in result.realtime["stop_reason"]
    assert len(result.iterations) == 1 and dev.vented
    c = load_cycles(tmp_path / "cycles.bin")
    stopped = c["supervisor"] == 1
    assert stopped.any() and np.all(c["cmd_mode"][stopped] == M_VENT)


def test_what_was_recorded_reopens_after_a_crash(tmp_path):
    """Kill the controller's outputs (as a crash would leave them): the trials and events saved
    as it went rebuild summary.json and results.nc."""
    from rehab_ilc.io.results import config_toml, open_results

    cfg = load_config(preset="impedance", overrides=FAST)
    (tmp_path / "config.toml").write_text(config_toml(cfg))
    result = run(cfg, out_dir=tmp_path)
    assert sorted(p.name for p in (tmp_path / "trials").iterdir()) == [f"trial_000{k}.npz" for k in (1, 2, 3)]
    recovered = recover(tmp_path).result
    assert recovered.iterations == json.loads(json.dumps(result.iterations))
    ds = open_results(tmp_path / "results.nc")
    np.testing.assert_allclose(ds["rms_error"].values, [it["rms_error"] for it in result.iterations])
    c = load_cycles(tmp_path / "cycles.bin")
    assert c["cycle"].size == result.realtime["cycles"] and np.all(np.diff(c["cycle"]) == 1)
    # a cycle log cut in the middle of a record (a crash mid-write) still loads
    raw = (tmp_path / "cycles.bin").read_bytes()
    (tmp_path / "cut.bin").write_bytes(raw[:-13])
    assert load_cycles(tmp_path / "cut.bin")["cycle"].size == c["cycle"].size - 1


def test_realtime_refuses_periods_outside_1_to_5_ms():
    with pytest.raises(RealtimeError, match=r"simulation.dt: .*1 to 5 ms"):
        check_realtime_config(load_config(preset="paper"))
    five_ms = ["simulation.dt=0.005"]
    # at 5 ms the default hold gains (set for 1 ms) are more than the sampled loop carries
    with pytest.raises(RealtimeError, match="realtime.hold_kp"):
        check_realtime_config(load_config(preset="impedance", overrides=five_ms))
    check_realtime_config(
        load_config(
            preset="impedance",
            overrides=five_ms
            + ["realtime.hold_kp=[200,200]", "realtime.hold_kd=[10,10]", "realtime.hold_ki=[100,100]"],
        )
    )


def test_quintic_meets_its_end_conditions_and_is_consistent():
    """The hold law's moves (homing, run-up): position, velocity and acceleration at both ends
    as asked, held outside [0, T], and the velocity the derivative of the position."""
    from rehab_ilc.trajectories import quintic

    p0, v0, a0, p1, v1, a1, T = [0.2, -0.4], [0.0, 1.0], [0.5, 0.0], [1.0, 0.3], [-0.7, 0.0], [0.0, 2.0], 0.6
    ref = quintic(p0, v0, a0, p1, v1, a1, T)
    np.testing.assert_allclose(ref(0.0), [p0, v0, a0], atol=1e-12)
    np.testing.assert_allclose(ref(T), [p1, v1, a1], atol=1e-12)
    np.testing.assert_allclose(ref(-1.0), [p0, v0, a0], atol=1e-12)
    np.testing.assert_allclose(ref(T + 1.0), [p1, v1, a1], atol=1e-12)
    h, t = 1e-6, 0.37
    pos = lambda s: ref(s)[0].copy()
    vel = lambda s: ref(s)[1].copy()
    np.testing.assert_allclose((pos(t + h) - pos(t - h)) / (2 * h), vel(t), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose((vel(t + h) - vel(t - h)) / (2 * h), ref(t)[2], rtol=1e-6, atol=1e-6)


def test_rest_phases_must_fit_the_rest():
    from rehab_ilc.io.config import ConfigError

    with pytest.raises(ConfigError, match="realtime.run_down"):
        load_config(preset="impedance", overrides=["realtime.rest=0.5", "realtime.run_up=0.4"])


def test_hold_gains_the_valves_cannot_carry_are_refused():
    """The default hold gains are far beyond what a loop with the PAM preset's 30 ms dead time
    carries; the preset's own pass; the error names the fields."""
    from rehab_ilc.control.stability import hold_radius

    pam = load_config(preset="impedance-pam")
    check_realtime_config(pam)
    assert hold_radius(pam, pam.arm_model())[0] < 1.0
    with pytest.raises(RealtimeError, match=r"realtime.hold_kp / hold_kd / hold_ki.*30 ms dead time"):
        check_realtime_config(
            load_config(
                preset="impedance-pam",
                overrides=["realtime.hold_kp=[300,300]", "realtime.hold_kd=[25,25]", "realtime.hold_ki=[200,200]"],
            )
        )
    check_realtime_config(load_config(preset="impedance"))  # the defaults, on torque actuators


class StallDevice(SimulatedDevice):
    """In trial ``trial``, the read after the command of sample ``at`` takes ``stall`` s: the
    controller's cycles fall behind (a pause)."""

    def __init__(self, cfg, trial, at, stall):
        super().__init__(cfg)
        self.trial, self.at, self.stall, self.sample, self.stalled = trial, at, stall, -1, False

    def write(self, command):
        super().write(command)
        self.sample = command.sample if command.trial == self.trial else -1

    def read(self):
        import time

        if not self.stalled and self.sample >= self.at:
            self.stalled = True
            time.sleep(self.stall)
        return super().read()


def _spy_learning(session) -> dict:
    """Wraps the session's learning step: per trial k, (its keyword arguments, theta_prev
    before, theta_prev after)."""
    seen = {}
    original = session.mem.finish_trial

    def finish(k, log, *a, **kw):
        before = session.mem.theta_prev.copy()
        out = original(k, log, *a, **kw)
        seen[k] = (kw, before, session.mem.theta_prev.copy())
        return out

    session.mem.finish_trial = finish
    return seen


def test_a_trial_that_could_not_run_on_time_is_not_learned_from(tmp_path):
    """A 150 ms stall in trial 2 skips ~150 samples (> realtime.max_late_samples): the trial is
    recorded with its metrics, an event says so, and the learning state stays as trial 1 left it.
    (The limit sits well above what this machine's own pauses cost a trial.)"""
    cfg = load_config(
        preset="impedance",
        overrides=[
            "simulation.iterations=2",
            "realtime.max_late_samples=120",
            "safety.max_contact_force=1000",
            "safety.max_velocity=100",
            "safety.stale_cycles=300",
            "safety.max_round_trip=0.3",
            "realtime.late_policy='skip'",
            "safety.max_skipped_samples=300",
        ],
    )
    session = RealtimeSession(cfg, StallDevice(cfg, 2, 500, 0.15), out_dir=tmp_path, home=False)
    seen = _spy_learning(session)
    result = session.run()
    assert len(result.iterations) == 2
    assert 2 in result.realtime["trials_not_learned"]
    # the preflight check of the machine's deadlines ran before the device opened
    pre = result.realtime["preflight_empty_loop"]
    assert pre["cycles"] == 1000 and pre["missed_fraction"] == pytest.approx(pre["missed"] / pre["cycles"])
    (event,) = [e for e in result.events if e["event"] == "trial_not_learned" and e["trial"] == 2]
    assert event["late_samples"] > cfg.realtime.max_late_samples
    kw, before, after = seen[2]
    assert kw["learn_from"] is False
    np.testing.assert_array_equal(before, after)
    saved = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "trial_not_learned" and e["trial"] == 2 for e in saved)


def test_a_pause_the_device_stood_still_through_changes_nothing():
    """late_policy "device" (the default) keeps the trial's time by the device's sample counter.
    A simulated device takes a sample per command, so a 150 ms stall of the loop in trial 2 is
    a pause it did not live either (as a rig paused with the controller by the machine): no
    sample is skipped (the deadlines it passed are missed, not skipped), and the numbers are those
    of the loop without a clock. By the wall clock ("skip") the same stall skips ~150 samples."""
    over = [
        "simulation.iterations=2",
        "realtime.rest=0.2",
        "realtime.run_up=0",
        "realtime.run_down=0",
        "realtime.preflight=0",
    ]
    cfg = load_config(preset="impedance", overrides=over)
    stalled = RealtimeSession(cfg, StallDevice(cfg, 2, 500, 0.15), home=False).run()
    rt = stalled.realtime
    assert rt["skipped_samples"] == 0 and rt["deadlines_passed"] >= 140, rt
    assert rt["missed_deadlines"] >= rt["deadlines_passed"]
    assert stalled.iterations == run(cfg).iterations
    skip_cfg = load_config(
        preset="impedance",
        overrides=over
        + ["realtime.late_policy='skip'", "safety.max_skipped_samples=300", "safety.max_contact_force=1000"],
    )
    skipping = RealtimeSession(skip_cfg, StallDevice(skip_cfg, 2, 500, 0.15), home=False).run().realtime
    assert skipping["skipped_samples"] >= 140 and skipping["deadlines_passed"] >= 140, skipping


def test_falling_far_behind_the_device_stops_before_the_reference_jumps():
    """A 600 ms stall in trial 2, skipped by the wall clock, past safety.max_skipped_samples
    (300 here, above what this machine's own pauses skip; the default is 20; force and velocity
    limits wide, as a CI pause's smaller skip can push the cuff past 40 N first): the supervisor
    stops (vent) in the late cycle instead of letting the law act on a reference 0.6 s ahead of
    the arm; the first trial is kept."""
    cfg = load_config(
        preset="impedance",
        overrides=[
            "simulation.iterations=2",
            "realtime.rest=0.2",
            "realtime.run_up=0",
            "realtime.run_down=0",
            "realtime.preflight=0",
            "realtime.late_policy='skip'",
            "safety.max_skipped_samples=300",
            "safety.stale_cycles=300",
            "safety.max_round_trip=0.3",
            "safety.max_contact_force=1000",
            "safety.max_velocity=100",
        ],
    )
    result = RealtimeSession(cfg, StallDevice(cfg, 2, 300, 0.6), home=False).run()
    (stop,) = [e for e in result.events if e["event"] == "protective_stop"]
    assert "samples behind the device" in stop["detail"] and stop["action"] == "vent"
    assert stop["trial"] == 2 and stop["skipped"] >= 500
    assert [it["k"] for it in result.iterations] == [1]


def test_lsl_streams_carry_every_cycle(tmp_path):
    """With realtime.lsl on, an LSL inlet (as a lab recorder, pulling while the session runs)
    receives the state and force of every cycle, equal to the cycle log, one period apart."""
    import threading

    pylsl = pytest.importorskip("pylsl")
    cfg = load_config(
        preset="impedance",
        overrides=[
            "simulation.iterations=1",
            "realtime.rest=0.005",
            "realtime.run_up=0",
            "realtime.run_down=0",
            "realtime.lsl=true",
            "realtime.lsl_name=rehab_ilc_test",
        ],
    )
    session = RealtimeSession(cfg, SimulatedDevice(cfg), realtime=False, home=False, out_dir=tmp_path)
    got, done = {}, threading.Event()

    def record(kind, inlet):
        rows, stamps = [], []
        while not (done.is_set() and len(rows) >= got["expected"]):
            chunk, ts = inlet.pull_chunk(timeout=0.2)
            rows += chunk
            stamps += ts
        got[kind] = (np.array(rows), np.array(stamps))

    readers = []
    for kind in ("state", "force"):
        (info,) = pylsl.resolve_byprop("name", f"rehab_ilc_test_{kind}", timeout=10)
        inlet = pylsl.StreamInlet(info, max_buflen=60)
        inlet.open_stream(timeout=10)
        readers.append(threading.Thread(target=record, args=(kind, inlet), daemon=True))
    for r in readers:
        r.start()
    result = session.run()
    c = load_cycles(tmp_path / "cycles.bin")
    got["expected"] = c["cycle"].size
    done.set()
    for r in readers:
        r.join(20)
    assert result.realtime["lsl"] == {"samples": c["cycle"].size, "failed": 0}
    state, stamps = got["state"]
    assert state.shape == (c["cycle"].size, 17)
    np.testing.assert_array_equal(state[:, 0], c["q1"])
    np.testing.assert_array_equal(state[:, 9], c["cmd2"])
    np.testing.assert_array_equal(state[:, 14], c["trial"])
    np.testing.assert_array_equal(got["force"][0][:, 0], c["f_x"])
    np.testing.assert_allclose(np.diff(stamps), cfg.simulation.dt, rtol=1e-6)


def test_muscle_arm_holds_through_homing_and_rests():
    """impedance-pam over the loop (continuous plant, no clock, the preset's own limits): the
    hold law, through the valves' lead compensation and with its feedforward taken ahead by
    the valves' delay (hold_preview), homes the arm, holds it, runs it down after a trial and
    up into the next without a stop, and the first trial starts where the simulation's does:
    it is the simulation's first trial."""
    cfg = load_config(
        preset="impedance-pam",
        overrides=["simulation.iterations=2", "realtime.home_time=0.5", "simulation.keep_trials='all'"],
    )
    s = RealtimeSession(cfg, SimulatedDevice(cfg, reset_each_trial=False), realtime=False)
    result = s.run()
    assert result.realtime["supervisor"] == "running", result.realtime["stop_reason"]
    assert len(result.iterations) == 2
    start = result.trials[0].x[0]
    assert np.abs(start[0:2] - s.mem.x0[0:2]).max() < 0.1 and np.abs(start[2:4] - s.mem.x0[2:4]).max() < 1.0, start
    sim = simulate(cfg).iterations
    first, first_sim = result.iterations[0]["rms_impedance_residual"], sim[0]["rms_impedance_residual"]
    np.testing.assert_allclose(first, first_sim, rtol=0.03)
    # the trial learned: the second has a smaller impedance residual than the first
    assert result.iterations[1]["rms_impedance_residual"][0] < result.iterations[0]["rms_impedance_residual"][0]


def test_hold_feedforward_looks_ahead_by_the_valves_delay():
    from rehab_ilc.realtime.loop import hold_preview

    pam = load_config(preset="impedance-pam")
    assert hold_preview(pam) == pytest.approx(pam.actuator.dead_time + pam.actuator.compensation_filter)
    raw = load_config(preset="impedance-pam", overrides=["actuator.lag_compensation=false"])
    assert hold_preview(raw) == pytest.approx(raw.actuator.dead_time + raw.actuator.lag)
    assert hold_preview(load_config(preset="impedance")) == 0.0


def test_samples_a_pause_disturbed_are_not_learned_from():
    """realtime.late_settle: the samples from a stall's late cycle to late_settle s after it
    keep the previous trial's theta (no Q-filter here, to see it sample for sample); the
    rest of the trial is learned from as usual."""
    cfg = load_config(
        preset="impedance",
        overrides=[
            "simulation.iterations=2",
            "realtime.late_settle=0.1",
            "realtime.preflight=0",
            "realtime.late_policy='skip'",
            "safety.max_contact_force=1000",
            "safety.max_velocity=100",
            "safety.stale_cycles=300",
            "safety.max_round_trip=0.3",
            "safety.max_skipped_samples=300",
        ],
        unset=["controller.q_filter_cutoff"],
    )
    session = RealtimeSession(cfg, StallDevice(cfg, 2, 500, 0.15), home=False)
    seen = _spy_learning(session)
    result = session.run()
    assert len(result.iterations) == 2
    kw, before, after = seen[2]
    mask = kw["learn_mask"]
    held = np.flatnonzero(~mask)
    # the stall: about 150 skipped samples from sample ~500 on, then 100 ms of settling (this
    # machine's own pauses may hold more)
    assert not mask[510:700].any() and mask.any(), held
    np.testing.assert_array_equal(after[~mask], before[~mask])
    assert not np.array_equal(after[mask], before[mask])  # learned everywhere else
    assert result.realtime["samples_not_learned"][1] == held.size


def test_over_a_continuous_plant_the_loop_converges_like_the_simulation():
    """Rests, run-downs and run-ups between trials (the plant never reset, no clock): the hold
    law with the cuff load cancelled starts every trial near the simulation's initial state,
    and the session learns as the simulation does; without the cancellation the patient's
    load drags each run-up 0.02 rad off, by an amount that varies, and the learning is worse."""

    def session(comp):
        cfg = load_config(
            preset="impedance",
            overrides=[
                "simulation.iterations=12",
                "realtime.home_time=0.5",
                "simulation.keep_trials='all'",
                f"realtime.hold_force_compensation={str(comp).lower()}",
            ],
        )
        s = RealtimeSession(cfg, SimulatedDevice(cfg, reset_each_trial=False), realtime=False)
        r = s.run()
        assert r.realtime["supervisor"] == "running", r.realtime["stop_reason"]
        start_error = np.array([np.abs(log.x[0, 0:2] - s.mem.x0[0:2]).max() for log in r.trials])
        return cfg, start_error, np.array([it["rms_impedance_residual"][0] for it in r.iterations])

    cfg, err, loop = session(True)
    sim = np.array([it["rms_impedance_residual"][0] for it in simulate(cfg).iterations])
    assert err.max() < 0.006, err
    # trial by trial within 30 % of the simulation's over the last five (their spread from trial
    # to trial, the patient's stiffness varying, is larger), and the same tenfold learning
    assert np.median(loop[-5:]) < 1.3 * np.median(sim[-5:]), (loop, sim)
    assert np.median(loop[-5:]) < 0.1 * loop[0]
    _, err_off, loop_off = session(False)
    assert err_off.min() > 3 * err.max(), (err_off, err)
    assert np.median(loop_off[-5:]) > np.median(loop[-5:]), (loop_off, loop)


def test_pauses_of_the_controller_do_not_stay_in_what_it_learned():
    """A PausingDevice runs on with the last command through ~20 ms pauses of the controller
    (4 per second, as this machine pauses it, through trials 1-6; deterministic): those trials
    carry the pauses' own error, and the trials after them learn back to what the same loop
    without pauses reaches, trial for trial (within 10 % from the third pause-free trial on).
    Without a clock: the device's counter tells the loop what it skipped."""
    from rehab_ilc.realtime.device import PausingDevice, random_pauses

    over = [
        "simulation.iterations=11",
        "realtime.home_time=0.5",
        "safety.max_skipped_samples=300",
        "safety.stale_cycles=300",
        "safety.max_round_trip=0.3",
    ]
    cfg = load_config(preset="impedance", overrides=over)
    rt = cfg.realtime
    device_time = rt.home_time + rt.rest + 6 * (cfg.trajectory.duration + rt.rest)
    dev = PausingDevice(cfg, random_pauses(4.0, 5, 35, device_time, cfg.simulation.dt, seed=3))
    paused = RealtimeSession(cfg, dev, realtime=False).run()
    clean = RealtimeSession(cfg, SimulatedDevice(cfg, reset_each_trial=False), realtime=False).run()
    assert paused.realtime["stop_reason"] is None and len(paused.iterations) == 11
    skipped = [dev.skipped_in_trial.get(k, 0) for k in range(1, 12)]
    assert all(s > 0 for s in skipped[1:6]) and not any(skipped[6:]), skipped
    # the loop saw what the device skipped: each trial's late samples cover its skips
    assert all(late >= s for late, s in zip(paused.realtime["late_samples_per_trial"], skipped, strict=False))
    res = lambda r: np.array([it["rms_impedance_residual"] for it in r.iterations])
    p, c = res(paused), res(clean)
    assert (p[1:6] > 1.2 * c[1:6]).any(), (p, c)  # the pauses cost the trials they hit
    np.testing.assert_allclose(p[8:], c[8:], rtol=0.10)


class FreezingDevice(SimulatedDevice):
    """Stands still for ``length`` periods from each of its writes in ``at``: it takes no sample
    and applies no command (a rig whose process the machine paused while the controller ran on)."""

    def __init__(self, cfg, at, length):
        super().__init__(cfg)
        self.at, self.length, self.writes, self.frozen, self.last = at, length, 0, False, None

    def write(self, command):
        self.writes += 1
        self.frozen = any(a <= self.writes < a + self.length for a in self.at)
        if not self.frozen:
            super().write(command)

    def read(self):
        if not (self.frozen and self.last is not None):  # frozen: the same packet again
            self.last = super().read()
        return self.last


def test_while_the_device_stands_still_the_trial_waits_for_it():
    """late_policy "device": cycles in which the device took no new sample send the last command
    again and do not advance the trial (the law runs once per device sample), so a device that
    stood still twice for 8 periods mid-trial gives simulate's numbers, bit for bit. Acting on
    the stale sample instead ("skip", as before) ran the reference 8 ms ahead of a frozen arm."""
    cfg = load_config(preset="impedance", overrides=FAST)
    freezes = dict(at=(300, 1500), length=8)
    waited = run(cfg, FreezingDevice(cfg, **freezes))
    assert waited.realtime["device_stood_still"] == 16
    assert waited.iterations == simulate(cfg).iterations
    skip = load_config(preset="impedance", overrides=FAST + ["realtime.late_policy='skip'"])
    ran_on = run(skip, FreezingDevice(skip, **freezes))
    assert ran_on.iterations != simulate(skip).iterations


def test_random_pauses_are_a_reproducible_schedule_within_their_bounds():
    from rehab_ilc.realtime.device import PausingDevice, random_pauses

    a = random_pauses(4.0, 5, 35, 100.0, 1e-3, seed=2)
    assert a == random_pauses(4.0, 5, 35, 100.0, 1e-3, seed=2)
    assert 300 < len(a) < 500  # about 4 per second over 100 s
    assert all(5 <= g <= 35 for g in a.values()) and max(a) < 100_000
    with pytest.raises(ValueError, match="gap_min <= gap_max"):
        random_pauses(4.0, 10, 5, 1.0, 1e-3)
    with pytest.raises(ValueError, match="rate_hz > 0"):
        random_pauses(0.0, 1, 5, 1.0, 1e-3)
    with pytest.raises(ValueError, match="gaps >= 1 period"):
        PausingDevice(load_config(preset="impedance"), {10: 0})


class RestartedCounterDevice(SimulatedDevice):
    """Its sample counter starts again from 0 after its ``at``-th write (a device that restarted
    its count); the arm itself runs on as before."""

    def __init__(self, cfg, at):
        super().__init__(cfg)
        self.at, self.writes, self.offset = at, 0, 0

    def write(self, command):
        super().write(command)
        self.writes += 1
        if self.writes == self.at:
            self.offset = self.seq

    def read(self):
        meas = super().read()
        meas.seq -= self.offset
        return meas


def test_a_sample_counter_that_goes_back_does_not_hang_the_trial():
    """late_policy "device" waits only while the counter repeats the sample acted on: one that
    went back (counting again from 0) is acted on, as before, not waited for until it passes
    its old count (which could be for ever, with nothing stale for the supervisor)."""
    cfg = load_config(preset="impedance", overrides=FAST)
    result = run(cfg, RestartedCounterDevice(cfg, 500))
    assert result.realtime["device_stood_still"] == 0
    assert result.iterations == simulate(cfg).iterations
