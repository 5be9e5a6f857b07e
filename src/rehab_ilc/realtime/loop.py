"""The real-time loop: the session of :func:`~rehab_ilc.simulation.session.simulate`, run
against a :class:`~rehab_ilc.realtime.device.Device` at the control period.

Each cycle: wait for its absolute deadline ``t0 + c dt`` (sleep, then spin for the last
``realtime.spin`` s; deadlines never drift), ``read`` -> supervisor -> law -> supervisor ->
``write``, then record. The law is the compiled one of the simulation
(:func:`~rehab_ilc.core.cycle.controller_cycle`), the learning between trials the
same :class:`~rehab_ilc.simulation.member.Member` step, run in the rest between trials
(off the trial's cycles) while the arm is held at the start posture.

Phases: ``home`` (a minimum-jerk move from the measured posture to the start posture,
``realtime.home_time``), then per trial ``trial`` (N+1 samples of the exercise) and ``rest``
(``realtime.rest`` s, at least one cycle). A cycle that starts after its deadline is late; a
cycle whose command goes out after the next deadline has missed it. ``realtime.late_policy``:
``"device"`` (default) follows the device's sample counter (``Measurement.seq``): the samples
the device took since the last cycle's are skipped (their rows repeat the last one and are
flagged; the device holds the last command meanwhile), and the rest of a late wake-up, which
the device did not live either (a simulated rig paused with the controller by the machine),
is not skipped: the trial does not run ahead of the plant;
``"skip"`` skips by the wall clock alone; ``"run"`` runs the samples late, the following
deadlines staying where they were.

Against a UDP rig the loop locks its phase to the rig's samples: the deadlines sit a quarter
period after the rig's ticks, so each command reaches the rig before its next tick.
Metrics: from the device's true state when it gives one (a simulated device or rig),
otherwise from the measurements (a real arm); ``summary.json`` says which.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypedDict

import numpy as np

from ..control.laws import S_YIELD
from ..core.cycle import W_CSTATE, W_E, W_ED, W_FM, W_LEAD, W_PCMD, W_QDM, W_QM, W_TAU, WORK_SIZE
from ..simulation.kernel import OK
from ..trajectories import quintic
from ._kernels import controller_period, hold_period, loop_context
from .clock import PriorityError, check_priority, empty_loop, realtime_priority, wait_until
from .device import M_PRESSURE, M_TORQUE, M_VENT, Command, DeviceError, Measurement, latch_cause
from .packets import F_LATCHED
from .recording import FIELD, PHASES, Recorder
from .supervisor import HOLD, STOPPED, VENT, Supervisor

if TYPE_CHECKING:
    from ..simulation.result import TrialLog
    from .lsl import LslOutlet

SUPERVISOR_CODES = {"running": 0, "stopped": 1, "armed": 2}


class _Timing(TypedDict):
    """What the cycles measure (microseconds) and count, for :meth:`RealtimeSession.report`."""

    compute_us: list[float]
    device_wait_us: list[float]
    cpu_us: list[float]
    lateness_us: list[float]
    missed: int
    skipped: int
    passed: int
    late: int
    waited: int


class RealtimeError(ValueError):
    """The configuration cannot run in real time; the message names the field."""


def check_realtime_config(cfg) -> None:
    """What the loop needs beyond the session's own checks: a control period of 1-5 ms, the
    scheduling ``realtime.priority`` asks for, and hold gains that the sampled loop (with the
    valves' lag and dead time) can carry.

    Parameters
    ----------
    cfg : Config
        The validated configuration (``simulation.dt``, ``realtime.priority``,
        ``realtime.hold_kp`` / ``hold_kd`` / ``hold_ki``, the arm and the actuator).

    Raises
    ------
    RealtimeError
        A check fails; the message names the field.
    """
    from ..control.stability import hold_radius, loop_refusal

    dt = cfg.simulation.dt
    if not (1e-3 - 1e-12 <= dt <= 5e-3 + 1e-12):
        raise RealtimeError(
            f"simulation.dt: the real-time loop runs at a control period of 1 to 5 ms (0.001 .. 0.005 s), got {dt:g}"
        )
    try:
        check_priority(cfg.realtime.priority)
    except PriorityError as err:
        raise RealtimeError(str(err)) from None
    radius, elbow = hold_radius(cfg, cfg.arm_model())
    if radius >= 1.0:
        rt = cfg.realtime
        raise RealtimeError(
            loop_refusal(
                "realtime.hold_kp / hold_kd / hold_ki",
                "the hold law of rests, homing and run-ups",
                cfg,
                (rt.hold_kp, rt.hold_kd, rt.hold_ki),
                f"at an elbow angle of {elbow:.3g} rad",
                radius,
                "lower them (the trial's controller.kp / kd are a safe start)",
            )
        )


def hold_preview(cfg) -> float:
    """How far ahead on its reference the hold law takes its model feedforward (s): what the
    muscles' valves delay a command by, the dead time plus the lag left after the lead-lag
    (``actuator.compensation_filter``, or the whole ``actuator.lag`` without it); 0 for a torque
    actuator. Why: the run-up into a trial moves at the trial's speed, and a feedforward that
    arrives 40 ms late (impedance-pam) left trials starting 0.2-0.3 rad off.

    Parameters
    ----------
    cfg : Config
        The validated configuration (``actuator``, ``simulation.dt``).

    Returns
    -------
    float
        The preview (s): ``actuator.dead_time`` plus the valves' remaining lag for muscles, 0
        otherwise.
    """
    from ..control.stability import valve_delay

    a = cfg.actuator
    if a.kind != "pam":
        return 0.0
    return a.dead_time + valve_delay(a, cfg.simulation.dt)[0]


def _fill_gaps(a) -> None:
    """Fill NaN rows of ``a`` (N, c) in place with the next finite row (the last one's for a tail)."""
    bad = np.isnan(a).any(axis=1)
    if not bad.any() or bad.all():
        return
    nxt = None
    for i in range(a.shape[0] - 1, -1, -1):
        if bad[i]:
            if nxt is not None:
                a[i] = a[nxt]
        else:
            nxt = i
    last_good = int(np.flatnonzero(~bad)[-1])
    a[last_good + 1 :] = a[last_good]


def simulate_loop(cfg, progress=None, stop=None):
    """The session of ``cfg`` through this loop against the in-process
    :class:`~rehab_ilc.realtime.device.SimulatedDevice`, cycles back to back (no clock): what
    :func:`~rehab_ilc.simulation.session.simulate` computes, sample for sample, and the way to
    simulate what runs in Python at every sample, outside the compiled trials: IMU angles
    (``[imu]``, fused by ``imufusion``).

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    progress : callable, optional
        ``progress(k, metrics)`` after each trial's learning step.
    stop : callable, optional
        ``stop()``, asked before each trial: True ends the session there.

    Returns
    -------
    SessionResult
        The trials, their metrics (of the true state) and the events.
    """
    from .device import SimulatedDevice

    return RealtimeSession(cfg, SimulatedDevice(cfg), realtime=False, home=False, progress=progress, stop=stop).run()


@dataclass
class _Pending:
    """A trial that ran, waiting for its learning step in the rest: its log, the samples that
    ran late, those skipped, and the samples to learn from (None: all)."""

    log: TrialLog
    late: int
    skipped: int
    mask: np.ndarray | None


class RealtimeSession:
    """One session of ``simulation.iterations`` trials against ``device``.

    Parameters
    ----------
    cfg : Config
        The validated configuration; in real time also checked by :func:`check_realtime_config`.
    device : Device
        The arm: a :class:`~rehab_ilc.realtime.device.SimulatedDevice`, a
        :class:`~rehab_ilc.realtime.device.UdpDevice` or a real arm's backend.
    out_dir : path-like, optional
        Record there as it goes (:mod:`rehab_ilc.realtime.recording`); None: no recording.
    realtime : bool, optional
        False runs the cycles back to back (a :class:`SimulatedDevice` steps on each write):
        what the tests use to compare with :func:`simulate` sample for sample.
    progress : callable, optional
        ``progress(k, metrics)`` after each trial's learning step.
    home : bool, optional
        Home the arm from its measured posture to the start posture (``realtime.home_time``),
        then a rest's run-up, before the first trial.
    stop_hold : float, optional
        After a stop, how long (s) the loop goes on holding (or venting, as the stop says),
        still supervised, before the session ends.
    on_preflight : callable, optional
        ``on_preflight(figures)`` after the ``realtime.preflight`` check of the machine's
        deadlines (before the device opens), with :func:`~rehab_ilc.realtime.clock.empty_loop`'s
        figures.
    stop : callable, optional
        ``stop()``, asked before each trial: when it returns True the session ends there (as
        :func:`~rehab_ilc.simulation.session.simulate`'s).

    Raises
    ------
    RealtimeError
        In real time, the configuration cannot run (:func:`check_realtime_config`).
    """

    def __init__(
        self,
        cfg,
        device,
        out_dir=None,
        realtime: bool = True,
        progress=None,
        home: bool = True,
        stop_hold: float = 0.5,
        on_preflight=None,
        stop=None,
    ):
        from ..simulation.member import Member

        if realtime:
            check_realtime_config(cfg)
        self.cfg = cfg
        self.device = device
        self.realtime = realtime
        # a device whose read waits for its clock's next sample paces the loop (Device.paced)
        self.paced = realtime and bool(getattr(device, "paced", False))
        self.progress = progress
        self.stop = stop
        self.home = home
        self.stop_hold = stop_hold
        self.mem = Member(cfg)
        self.dt = cfg.simulation.dt
        self.pam = cfg.actuator.kind == "pam"
        self.recorder = Recorder(out_dir) if out_dir is not None else None
        self.supervisor = Supervisor(cfg.safety, log_event=self._log_event)
        self._init_controller()
        self._init_counters()
        rt = cfg.realtime
        self.q_start = self.mem.q_des[0].copy()
        self.start_ref = np.zeros((3, 2))
        self.start_ref[0] = self.q_start
        traj = self.mem.traj
        # the run-up ends in the trial's initial state: q_d(0) (plus the configured initial error), q_d'(0), q_d''(0)
        self.run_up = (
            quintic(self.q_start, 0.0, 0.0, self.mem.x0[0:2], self.mem.x0[2:4], traj.qdd[0], rt.run_up)
            if rt.run_up > 0
            else None
        )
        self.zero2 = np.zeros(2)
        self.cycle = 0
        self.t0: float | None = None  # the first deadline's clock time, set by _align
        self.hold_target: np.ndarray | None = None
        self.truth_seen = False
        self.last_meas: Measurement | None = None
        self.acted_seq: int | None = None  # the device sample the last cycle acted on (late_policy "device")
        self.last_command: Command | None = None
        self.device_failure: str | None = None  # a read's DeviceError, stopped on in the cycle
        self.lsl: LslOutlet | None = None
        self.lsl_report: dict | None = None
        self.preflight: dict | None = None
        self.on_preflight = on_preflight  # called with the preflight figures before the device opens
        if rt.lsl:
            import os

            from .lsl import LslOutlet

            self.lsl = LslOutlet(rt.lsl_name, self.dt, source_id=f"{rt.lsl_name}-{os.getpid()}")

    def _init_controller(self) -> None:
        """The controller's work arrays and the hold law's gains and state, in the loop's compiled
        context (:func:`~rehab_ilc.realtime._kernels.loop_context`)."""
        cfg = self.cfg
        self.work = np.zeros(WORK_SIZE)
        self.phi = np.zeros((2, self.mem.m))
        rt = cfg.realtime
        self.hold_kp, self.hold_kd, self.hold_ki = (np.asarray(g, float) for g in (rt.hold_kp, rt.hold_kd, rt.hold_ki))
        self.hold_integ = np.zeros(2)
        self.hold_lead = np.zeros(4)  # the hold law's lead compensation of the valves (muscles)
        self.hold_first = True  # the next hold cycle starts a hold (after a trial, at homing, at a stop)
        self.hold_preview = hold_preview(cfg)
        self.ctx = loop_context(
            self.mem.ctrl,
            self.mem.plant,
            self.dt,
            (self.mem.q_des, self.mem.qd_des, self.mem.f_des),
            self.phi,
            self.work,
            (self.hold_kp, self.hold_kd, self.hold_ki),
            self.hold_integ,
            self.hold_lead,
        )

    def _init_counters(self) -> None:
        """What the cycles and the trials count and record, for the report."""
        self.late_rows: np.ndarray | None = None  # the samples of the trial in progress that ran late or were skipped
        self.last_late = False
        self.not_learned_samples: list[int] = []  # per trial, the samples a late_settle mask kept out
        self.late_samples: list[int] = []  # per trial, the samples that ran late or were skipped
        self.skipped_samples: list[int] = []  # per trial, the samples skipped (the device took them unseen)
        self.trial_skipped = 0
        self.loop_events: list[dict] = []  # the loop's own events (the supervisor keeps its own)
        self.timing: _Timing = {
            "compute_us": [],
            "device_wait_us": [],
            "cpu_us": [],
            "lateness_us": [],
            "missed": 0,
            "skipped": 0,
            "passed": 0,
            "late": 0,
            "waited": 0,
        }
        self.learning_ms: list[float] = []

    def warm_up(self) -> None:
        """Load every compiled function the cycles and the rests call, with the types they will
        see, before the first deadline: a first call loads from numba's cache (milliseconds)."""
        from ..simulation.member import Member
        from ..simulation.result import TrialLog

        mem = Member(self.cfg, self.mem.setup)  # its own learning state; the shared set-up is not recomputed
        ctx = loop_context(
            mem.ctrl,
            mem.plant,
            self.dt,
            (mem.q_des, mem.qd_des, mem.f_des),
            self.phi.copy(),
            self.work.copy(),
            (self.hold_kp, self.hold_kd, self.hold_ki),
            np.zeros(2),
            np.zeros(4),
        )
        hold_period(ctx, self.start_ref, self.start_ref, True, True)
        log = TrialLog.empty(mem.n, mem.m, mem.u_ff, 1.0, 1)
        controller_period(ctx, 0, mem.u_ff, mem.theta_prev, log.theta)
        for name in log._BUFFERS:
            getattr(log, name)[:] = 0.0
        log.x[:, 0:4] = np.concatenate([mem.q_des, mem.qd_des], axis=1)
        mem.finish_trial(1, log, OK, mem.n - 1, -1, owned=True)
        if self.pam:  # the muscles' torque each sample logs
            from ..models.actuator import pam_torque

            pam_torque(mem.plant.pam, mem.plant.tl_gain, 3.0, 3.0, 3.0, 3.0, 0.0, 0.0)
        self.device.warm_up()  # a simulated device's own compiled pieces too

    # ---- plumbing ---------------------------------------------------------------------------
    def _log_event(self, e: dict) -> None:
        e = {**e, "time": None if self.t0 is None else time.perf_counter() - self.t0}
        if self.recorder is not None:
            self.recorder.event(e)

    def _wait(self, deadline: float) -> float:
        if not self.realtime:
            return deadline
        return wait_until(deadline, self.cfg.realtime.spin)

    def _align(self) -> None:
        """Deadlines a quarter period after the device's samples (devices that stream on their own clock)."""
        if not self.realtime:
            self.t0 = 0.0
            return
        if self.paced:  # the device's reads pace the loop: no deadlines of its own to align
            self.t0 = time.perf_counter()
            return
        first = self.device.read()
        end = time.perf_counter() + 0.5
        while time.perf_counter() < end:
            m = self.device.read()
            if m is not None and first is not None and m.seq != first.seq:
                self.t0 = time.perf_counter() + 0.25 * self.dt
                return
            if first is None:
                first = m
        self.t0 = time.perf_counter() + self.dt

    def _set_measurement(self, meas) -> None:
        w = self.work
        w[W_QM : W_QM + 2] = meas.q
        w[W_QDM : W_QDM + 2] = meas.qd
        w[W_FM : W_FM + 2] = meas.force if self.cfg.patient.enabled else 0.0

    def _hold_command(self, ref, trial=0, sample=0, force_comp=None, ff_ref=None) -> Command:
        if force_comp is None:
            force_comp = self.cfg.realtime.hold_force_compensation
        hold_period(self.ctx, ref, ref if ff_ref is None else ff_ref, self.hold_first, force_comp)
        self.hold_first = False
        if self.pam:
            return Command(M_PRESSURE, self.work[W_PCMD : W_PCMD + 4].copy(), trial, sample)
        return Command(M_TORQUE, np.concatenate([self.work[W_TAU : W_TAU + 2], self.zero2]), trial, sample)

    def _stopped_command(self, meas) -> Command:
        if self.supervisor.action == HOLD and meas is not None:
            if meas.raw is not None:
                # the stop's hold on the device's fast channel, where it has one: a coarse
                # quantum in the law's measurement would hold a posture the arm is not in
                meas = Measurement(meas.t, meas.seq, meas.raw[0:2], meas.raw[2:4], meas.pressure, meas.raw[4:6])
            if self.hold_target is None:
                self.hold_target = np.zeros((3, 2))
                self.hold_target[0] = meas.q
            self._set_measurement(meas)
            cmd = self._hold_command(self.hold_target, force_comp=False)  # the stop's hold: position alone
            if all(math.isfinite(v) for v in cmd.values):
                return cmd
        return Command(M_VENT, np.zeros(4))

    # ---- one cycle ------------------------------------------------------------------------
    def _cycle(self, phase: str, trial: int, sample: int, law):
        """One period. ``law(meas, skipped) -> Command`` for a running supervisor, ``skipped`` the
        samples a late wake-up jumped over (the law runs sample ``sample + skipped``: the one
        whose deadline is now). Returns ``(measurement, skipped)``; ``skipped`` -1: the device
        took no sample since the last cycle's (late_policy "device"), the law did not run and the
        caller's sample does not advance.

        Wait for the deadline, read (:meth:`_read`), count the samples to skip
        (:meth:`_skips`), check and command (:meth:`_command`), write, then account for the
        timing (:meth:`_time`) and record the cycle (:meth:`_record`). On a device that paces
        the loop (:attr:`Device.paced`) the cycle starts at once and waits in the read for the
        device's next sample; it is late by the samples the device took since the last one
        acted on."""
        if self.paced:
            deadline = start = time.perf_counter()
            meas, t_read, cpu_start = self._read(deadline, start)
            # the cycle's deadline was the sample's arrival: its command is due a period after
            deadline = t_read
            lateness = self.dt * self._unseen(meas)
        else:
            deadline = self.t0 + self.cycle * self.dt
            start = self._wait(deadline)
            lateness = start - deadline
            meas, t_read, cpu_start = self._read(deadline, start)
        passed, skipped, new_sample = self._skips(lateness, meas)
        sample += skipped
        if self.device_failure is not None:  # the read failed: a protective stop, vented
            self.supervisor.stop(self.cycle, trial, sample, self.device_failure, VENT)
            self.device_failure = None
        cmd = self._command(trial, sample, meas, skipped, new_sample, law)
        try:
            self.device.write(cmd)
        except DeviceError as err:
            self.supervisor.stop(self.cycle, trial, sample, f"the device refused the command: {err}", VENT)
        self.last_command = cmd
        end = time.perf_counter() if self.realtime else deadline
        # compute: from the read that brought this cycle's sample to the command sent (read ->
        # supervisor -> law -> write); the wait for a device's late sample before it is not
        # the controller's work and is counted apart
        compute = end - t_read if self.realtime else 0.0
        device_wait = t_read - start if self.realtime else 0.0
        self._time(deadline, lateness, end, compute, device_wait, cpu_start)
        self.last_meas = meas
        if meas is not None and new_sample:
            self.acted_seq = meas.seq
        if self.recorder is not None:
            times = (lateness, compute, device_wait)
            self._record(self.recorder, phase, (trial, sample), self._since_t0(deadline), times, meas, cmd, skipped)
        if self.lsl is not None:
            state = SUPERVISOR_CODES[self.supervisor.state]
            self.lsl.push(self._since_t0(deadline), meas, cmd, PHASES[phase], trial, sample, state)
        # the deadlines stay on the wall clock's grid (the device's samples come on it too); the
        # trial's samples advance by what the device took
        self.cycle += 1 + passed
        self.timing["skipped"] += skipped
        self.timing["passed"] += passed
        if not new_sample:
            self.timing["waited"] += 1
            return meas, -1
        return meas, skipped

    def _since_t0(self, deadline: float) -> float:
        """The cycle's time (s since t0): its deadline's, or on a device that paces the loop its
        place on the device's clock (its cycle count)."""
        return self.cycle * self.dt if self.paced or self.t0 is None else deadline - self.t0

    def _unseen(self, meas: Measurement | None) -> int:
        """The samples the device took between the one the loop last acted on and ``meas``."""
        if meas is None or self.acted_seq is None:
            return 0
        return max(0, meas.seq - self.acted_seq - 1)

    def _read(self, deadline: float, start: float) -> tuple[Measurement | None, float, float]:
        """The device's sample, ``(meas, t_read, cpu_start)``: when the device's sample is late
        (the one of the last cycle again), waited for up to half a period before the supervisor
        calls it stale; ``t_read`` (s, perf_counter) the read that brought it."""
        t_read, cpu_start = start, time.thread_time()
        try:
            meas = self.device.read()
        except DeviceError as err:
            # a device that cannot give a sample (a sensor at its rail, a card gone): the cycle
            # stops the arm with the device's reason, and the session keeps what it recorded
            self.device_failure = f"the device failed: {err}"
            return None, time.perf_counter(), cpu_start
        if self.paced:  # the read waited for the device's next sample
            return meas, time.perf_counter(), cpu_start
        if self.realtime and meas is not None and self.last_meas is not None and meas.seq == self.last_meas.seq:
            wait_until = deadline + 0.5 * self.dt
            while meas.seq == self.last_meas.seq and time.perf_counter() < wait_until:
                t_read, cpu_start = time.perf_counter(), time.thread_time()
                meas = self.device.read()
        return meas, t_read, cpu_start

    def _skips(self, lateness: float, meas: Measurement | None) -> tuple[int, int, bool]:
        """``(passed, skipped, new_sample)`` after a wake-up ``lateness`` s late: the deadlines
        that passed meanwhile (a pause), of them the samples the law skips (``realtime.late_policy``),
        and whether the device took a sample since the one the law last ran on."""
        policy = self.cfg.realtime.late_policy
        if self.paced:
            # on the device's clock the deadlines that passed are the samples it took unseen
            passed = self._unseen(meas) if policy != "run" else 0
            new_sample = meas is None or self.acted_seq is None or meas.seq != self.acted_seq
            return passed, passed, new_sample
        passed = int(lateness // self.dt) if self.realtime and lateness > self.dt and policy != "run" else 0
        skipped = passed if policy == "skip" else 0
        new_sample = True
        if policy == "device":
            # the trial runs on the device's clock: skip the samples the device took since the
            # one the law last ran on (an arm keeps moving through the controller's pause), not
            # the rest of the deadlines a late wake-up passed, which the device did not live
            # either (a rig frozen with the controller by a pause of the whole machine); and
            # where the device has taken no sample since (its clock stood still: a rig paused
            # alone), the trial waits for it. Without a clock too: a device whose counter jumps
            # did take those samples
            lived = passed
            if meas is not None and self.acted_seq is not None:
                lived = meas.seq - self.acted_seq - 1
                # the very sample acted on: none new (a counter that went back, a device that
                # restarted, is acted on as before: waiting for it to pass the old count could
                # wait for ever, with nothing stale for the supervisor to stop on)
                new_sample = meas.seq != self.acted_seq
            skipped = max(0, lived)
        return passed, skipped, new_sample

    def _command(self, trial: int, sample: int, meas, skipped: int, new_sample: bool, law) -> Command:
        """The period's command: the supervisor checks the measurement, then the law's command;
        a stopped supervisor's command (:meth:`_stopped_command`) when either fails."""
        sup = self.supervisor
        ok = sup.check_measurement(self.cycle, trial, sample, meas, skipped)
        if not ok:
            return self._stopped_command(meas)
        if meas is None:  # nothing measured yet: hold nothing, vent
            return Command(M_VENT, np.zeros(4))
        if not new_sample and self.last_command is not None:
            # no new sample to act on: the last command again (the device holds it anyway; the
            # watchdog wants a command every period), and the law runs on the device's next
            return self.last_command
        cmd = law(meas, skipped)  # on stale data (within stale_cycles) the law acts on the last good sample
        if not sup.check_command(self.cycle, trial, sample, cmd.values):
            return self._stopped_command(meas)
        return cmd

    def _time(self, deadline: float, lateness: float, end: float, compute: float, device_wait: float, cpu_start: float):
        """The cycle's timing (s) into ``self.timing``: late (woken more than half a period after
        its deadline), missed (the command out more than a period after it)."""
        self.last_late = lateness > 0.5 * self.dt
        if not self.realtime:
            return
        self.timing["compute_us"].append(compute * 1e6)
        self.timing["device_wait_us"].append(device_wait * 1e6)
        self.timing["cpu_us"].append((time.thread_time() - cpu_start) * 1e6)
        self.timing["lateness_us"].append(lateness * 1e6)
        if lateness > 0.5 * self.dt:
            self.timing["late"] += 1
        # on a device that paces the loop, a deadline missed is a sample the device took that
        # no command answered (counted as passed); the wall clock is not the device's
        if end > deadline + self.dt and not self.paced:
            self.timing["missed"] += 1

    def _record(self, recorder: Recorder, phase: str, at: tuple, t: float, times: tuple, meas, cmd, skipped: int):
        """The cycle's row of the cycle log: ``at`` = ``(trial, sample)``, ``t`` its deadline (s
        since t0), ``times`` = ``(lateness, compute, device_wait)`` (s)."""
        trial, sample = at
        lateness, compute, device_wait = times
        r = recorder.row()
        r[:] = np.nan
        r[FIELD["cycle"]], r[FIELD["phase"]], r[FIELD["trial"]], r[FIELD["sample"]] = (
            self.cycle,
            PHASES[phase],
            trial,
            sample,
        )
        r[FIELD["deadline"]] = t
        r[FIELD["lateness_us"]], r[FIELD["compute_us"]] = lateness * 1e6, compute * 1e6
        if meas is not None:
            r[FIELD["seq"]] = meas.seq
            r[FIELD["q1"] : FIELD["q2"] + 1] = meas.q
            r[FIELD["qd1"] : FIELD["qd2"] + 1] = meas.qd
            r[FIELD["p1"] : FIELD["p4"] + 1] = meas.pressure
            r[FIELD["f_x"] : FIELD["f_y"] + 1] = meas.force
            r[FIELD["flags"]] = meas.flags
        r[FIELD["cmd_mode"]] = cmd.mode
        r[FIELD["cmd1"] : FIELD["cmd4"] + 1] = cmd.values
        r[FIELD["supervisor"]] = SUPERVISOR_CODES[self.supervisor.state]
        r[FIELD["skipped"]] = skipped
        r[FIELD["device_wait_us"]] = device_wait * 1e6

    # ---- phases ---------------------------------------------------------------------------
    def _hold_phase(self, phase: str, duration: float, target_of, trial=0, work=None):
        """Cycles of the hold law for ``duration`` s (at least one); ``work()`` runs once after
        the first cycle's command went out (the learning step during a rest)."""
        n = max(1, int(round(duration / self.dt)))
        c = 0
        while c < n:
            if not self.supervisor.running:
                return False

            def law(meas, skipped, c=c):
                self._set_measurement(meas)
                t = (c + skipped) * self.dt
                # the model feedforward from ahead on the reference, by what the valves delay it
                ff = target_of(t + self.hold_preview).copy() if self.hold_preview > 0 else None
                return self._hold_command(target_of(t), trial, 0, ff_ref=ff)

            meas, skipped = self._cycle(phase, trial, c, law)
            if work is not None:  # once, after the first cycle
                work(meas)
                work = None
            c += 1 + skipped
        return self.supervisor.running

    def _home_targets(self, meas):
        """A quintic from the measured posture at rest to the start posture at rest."""
        q_from = meas.q.copy() if meas is not None else self.q_start.copy()
        return quintic(q_from, 0.0, 0.0, self.q_start, 0.0, 0.0, self.cfg.realtime.home_time)

    def _rest_targets(self, meas=None):
        """Back to the start posture, held there, then (realtime.run_up) the run-up into the
        trial's initial state. From ``meas`` (the state a trial ended in: the paper's exercise
        ends moving) the first ``realtime.run_down`` s of the rest are a quintic from that
        position and velocity to the start posture at rest, so the hold does not stop the arm
        (and the patient's limb) with a step in its reference."""
        rt = self.cfg.realtime
        hold_for = rt.rest - rt.run_up
        run_down = (
            quintic(meas.q.copy(), meas.qd.copy(), 0.0, self.q_start, 0.0, 0.0, rt.run_down)
            if meas is not None and rt.run_down > 0
            else None
        )

        def target(t):
            if self.run_up is not None and t >= hold_for:
                return self.run_up(t - hold_for)
            if run_down is not None:
                return run_down(t)
            return self.start_ref

        return target

    def _learn_mask(self):
        """The samples of the trial just run that may be learned from: all but those from a
        late or skipped sample to ``realtime.late_settle`` s after it (None: all, or no
        setting). A pause leaves the arm a transient that is not the exercise's; learning it
        would write a non-repeating disturbance into u_ff / theta."""
        settle = self.cfg.realtime.late_settle
        if settle is None or self.late_rows is None or not self.late_rows.any():
            return None
        late = self.late_rows
        reach = int(round(settle / self.dt))
        mask = np.ones(late.size, dtype=bool)
        for i in np.flatnonzero(late):
            mask[i : i + reach + 1] = False
        return mask

    def _trial(self, k: int):
        """Trial ``k``: returns (log, completed)."""
        from ..simulation.result import TrialLog

        mem, w = self.mem, self.work
        n = mem.n
        log = TrialLog.empty(n, mem.m, mem.u_ff, float(mem.factors[k - 1]), k)
        w[W_CSTATE : W_CSTATE + 7] = 0.0  # the law starts every trial afresh, as in the simulation
        w[W_LEAD : W_LEAD + 4] = 0.0
        self.phi[:] = 0.0
        self.device.start_trial(k)
        self.hold_first = True  # a hold after this trial (rest, or a stop) starts afresh
        self.late_rows = np.zeros(n, dtype=bool)
        self.trial_skipped = 0
        theta = log.theta
        i = 0
        last = -1
        while i < n:
            if not self.supervisor.running:
                return log, False

            def law(meas, skipped, i=i):
                j = min(i + skipped, n - 1)  # a late cycle runs the sample whose deadline is now
                self._set_measurement(meas)
                controller_period(self.ctx, j, mem.u_ff, mem.theta_prev, theta)
                if self.pam:
                    return Command(M_PRESSURE, w[W_PCMD : W_PCMD + 4].copy(), k, j)
                return Command(M_TORQUE, np.array([w[W_TAU], w[W_TAU + 1], 0.0, 0.0]), k, j)

            meas, skipped = self._cycle("trial", k, i, law)
            if skipped < 0:  # the device's clock stood still: the same sample next cycle
                continue
            self.trial_skipped += skipped
            j = min(i + skipped, n - 1)
            if skipped or self.last_late:
                self.late_rows[max(last + 1, 0) : j + 1] = True
            if last >= 0:  # samples skipped by a late cycle repeat the last row that ran
                for s in range(last + 1, j):
                    for name in log._BUFFERS:
                        getattr(log, name)[s] = getattr(log, name)[last]
            if meas is not None:  # what was measured is kept, also in the cycle of a stop
                self._log_sample(log, j, meas, last)
            if meas is not None and self.supervisor.running:  # what the law did, when it ran
                log.yielded[j] = w[W_CSTATE + S_YIELD]
                log.e_meas[j] = w[W_E : W_E + 2]
                log.ed_meas[j] = w[W_ED : W_ED + 2]
                log.tau_cmd[j] = w[W_TAU : W_TAU + 2]
                if self.pam:
                    log.pressure_cmd[j] = w[W_PCMD : W_PCMD + 4]
                else:
                    log.tau[j] = w[W_TAU : W_TAU + 2]
            if last < 0 and j > 0:  # the trial's first cycle was late: its first rows are the one that ran
                for name in log._BUFFERS:
                    getattr(log, name)[:j] = getattr(log, name)[j]
            last = j
            i = j + 1
        self.last_sample = last  # the last sample that ran (later ones were skipped by a late cycle)
        return log, True

    def _log_sample(self, log, i, meas, last):
        log.q_meas[i] = meas.q
        log.qd_meas[i] = meas.qd
        log.force_meas[i] = meas.force if self.cfg.patient.enabled else 0.0
        if meas.truth is not None:
            self.truth_seen = True
            log.x[i] = meas.truth[0:12]
            log.force[i] = meas.truth[12:14] if self.cfg.patient.enabled else 0.0
            if last >= 0:
                # q'' of the period that just ended (and of samples skipped since, which held the input)
                log.qdd[last:i] = meas.truth[14:16]
        else:  # a real arm: what was measured stands for the state
            log.x[i, 0:2], log.x[i, 2:4], log.x[i, 8:12] = meas.q, meas.qd, meas.pressure
            log.force[i] = log.force_meas[i]
        if self.pam:
            from ..models.actuator import pam_torque

            # the muscles' torque: of the true state where the device reports it, else the model's
            # torque at the measured pressures and angles (what a real arm's sensors give)
            x = meas.truth if meas.truth is not None else log.x[i]
            log.tau[i] = pam_torque(self.mem.plant.pam, self.mem.plant.tl_gain, x[8], x[9], x[10], x[11], x[0], x[1])

    # ---- the session ----------------------------------------------------------------------
    def run(self):
        """Run the session; returns the :class:`SessionResult` (with ``realtime`` timing and events).

        In real time, the session (preflight included) runs under the scheduling
        ``realtime.priority`` asks for, and the calling thread's own is put back after. The
        warm-up before it does not: loading (or, on a cold cache, compiling) the kernels is
        CPU-bound work that a real-time priority would run ahead of everything else.

        Returns
        -------
        SessionResult
            The trials run (an incomplete last one after a stop), their metrics, the
            supervisor's and the loop's events, and ``realtime`` (:meth:`report`).

        Raises
        ------
        DeviceError
            The device cannot be opened, or is latched since before the session.
        """
        self.warm_up()
        with realtime_priority(self.cfg.realtime.priority if self.realtime else 0):
            return self._run()

    def _run(self):
        """The session: the preflight, the device opened and the first sample checked
        (:meth:`_start`), homing, then trial after trial, each followed by its rest in which the
        learning step runs (:meth:`_learn`); after a stop the arm held a moment, still
        supervised. The device is left in its safe state and closed whatever happens."""
        import gc

        cfg, result, rt = self.cfg, self.mem.result, self.cfg.realtime
        if self.realtime and rt.preflight > 0:
            # what the machine gives a loop that does nothing, before the arm is touched
            self.preflight = empty_loop(rt.preflight, self.dt, rt.spin)
            if self.on_preflight is not None:
                self.on_preflight(self.preflight)
        self.device.open()
        # no collector pauses inside the cycles: it runs in the rests (learning step) instead
        gc_was_enabled = gc.isenabled()
        gc.collect()
        gc.disable()
        try:
            meas = self._start()
            if self.home:
                self.hold_integ[:] = 0.0
                self._hold_phase("home", rt.home_time, self._home_targets(meas))
                # ... then the rest's run-up into the first trial
                self._hold_phase("home", rt.rest, self._rest_targets())
            k = 1
            while self.supervisor.running and k <= cfg.simulation.iterations:
                if self.stop is not None and self.stop():
                    break
                log, completed = self._trial(k)
                if not completed:
                    log.completed = False
                    self._finish_qdd(log, None, cut=True)
                    result.trials.append(log)
                    if self.recorder is not None:
                        self.recorder.trial(log, None)
                    break
                pending = _Pending(log, int(self.late_rows.sum()), self.trial_skipped, self._learn_mask())

                def learn(meas, k=k, pending=pending):
                    self._learn(k, pending, meas)

                self._hold_phase("rest", rt.rest, self._rest_targets(self.last_meas), trial=k, work=learn)
                if len(result.iterations) < k:  # the rest was cut by a stop before the learning ran
                    self._learn(k, pending, None)
                k += 1
            if self.supervisor.state == STOPPED:
                # hold (or vent, as the stop says) a moment so the stop settles, still supervised, then end
                n = max(1, int(round(self.stop_hold / self.dt)))
                for c in range(n):
                    self._cycle("stopped", 0, c, lambda m, s: Command(M_VENT, np.zeros(4)))
        except KeyboardInterrupt:
            self.supervisor.request_estop("Ctrl-C")
            self.supervisor.check_measurement(self.cycle, 0, 0, None)
        finally:
            self.device.safe_state()
            self.device.close()
            if self.lsl is not None:
                self.lsl_report = self.lsl.close()
            if gc_was_enabled:
                gc.enable()
        result.events.extend(self.supervisor.events)
        result.events.extend(self.loop_events)
        result.realtime = self.report()
        if self.recorder is not None:
            self.recorder.sync()
            self.recorder.close()
        return result

    def _start(self):
        """The session's clock (t0) and the device's first sample, refused when the device is
        latched since before the session; the device's sample counter from here on."""
        self._align()
        if self.lsl is not None:  # the streams' stamps: LSL's clock at t0 plus each deadline
            self.lsl.clock0 = self.lsl.clock() + ((self.t0 - time.perf_counter()) if self.realtime else 0.0)
        meas = self.device.read()
        if meas is not None and meas.flags & F_LATCHED:
            # vented and latched by the device before this session: no command would move the
            # arm, and the session would end on its first check as if it had done it
            url = getattr(self.device, "url", "URL")
            raise DeviceError(
                f"the rig is latched ({latch_cause(meas.flags)}) since before this session and moves nothing "
                f"until it is cleared: once the arm and the patient are checked, rehab-ilc rig reset --rig {url}"
            )
        # late_policy "device" counts what the device took since, from the very first cycle
        # (whose sample is this one or a later; on a device that paces the loop, the next one)
        self.last_meas = meas
        self.acted_seq = None if meas is None else meas.seq - (0 if self.paced else 1)
        return meas

    def _finish_qdd(self, lg, meas, cut: bool = False) -> None:
        """The trial's q'' complete (``meas`` the first sample after it, None after a stop; a
        trial ``cut`` by a stop keeps no number past the cut)."""
        # the last sample's q'' comes with the first measurement after the trial
        if meas is not None and meas.truth is not None:
            lg.qdd[self.last_sample :] = meas.truth[14:16]
        if not cut:
            _fill_gaps(lg.qdd)  # rows of q'' a late first cycle left: the next one known
        if not self.truth_seen:
            # a real arm measures no q'': the measured rates differentiated, for the metrics and
            # the therapy's calibration fits (a trial cut by a stop: up to the cut)
            lg.qdd[:] = np.gradient(lg.x[:, 2:4], self.dt, axis=0)

    def _learn(self, k: int, pending: _Pending, meas) -> None:
        """Trial ``k``'s learning step, in the rest after it (``meas`` the rest's first sample,
        None when a stop cut the rest): its metrics, what it teaches the next trial unless too
        many of its samples ran late, the record and the progress."""
        import gc

        rt = self.cfg.realtime
        lg = pending.log
        self._finish_qdd(lg, meas)
        t0 = time.perf_counter()
        taught = rt.max_late_samples is None or pending.late <= rt.max_late_samples
        mask = pending.mask
        self.not_learned_samples.append(0 if mask is None or not taught else int((~mask).sum()))
        metrics = self.mem.finish_trial(k, lg, OK, self.mem.n - 1, -1, owned=True, learn_from=taught, learn_mask=mask)
        # what a pause cost this trial (its metrics carry the pause's own error): the samples
        # that ran late or were skipped, and of them those the device took without the controller
        self.late_samples.append(pending.late)
        self.skipped_samples.append(pending.skipped)
        if not taught:
            e = {
                "cycle": self.cycle,
                "trial": k,
                "event": "trial_not_learned",
                "late_samples": pending.late,
                "detail": f"{pending.late} samples of the trial ran late or were skipped "
                f"(realtime.max_late_samples = {rt.max_late_samples}): recorded, not learned from",
            }
            self.loop_events.append(e)
            if self.recorder is not None:
                self.recorder.event(e)
        gc.collect(0)
        self.learning_ms.append((time.perf_counter() - t0) * 1e3)
        if self.recorder is not None:
            self.recorder.trial(lg, metrics)
            self.recorder.event({"cycle": self.cycle, "trial": k, "event": "trial_done", "metrics": metrics})
            self.recorder.sync()  # to the disk now, in the rest, not at the next trial's start
        if self.progress:
            self.progress(k, metrics)

    def _device_description(self) -> dict:
        """:meth:`Device.describe`, or the class's name for a device that does not derive from
        :class:`~rehab_ilc.realtime.device.Device`."""
        describe = getattr(self.device, "describe", None)
        return describe() if callable(describe) else {"backend": type(self.device).__name__}

    def report(self) -> dict:
        """Timing, supervisor and link figures of the run (the ``realtime`` block of summary.json).

        Returns
        -------
        dict
            The period, the cycles, the device (its backend and address), the supervisor's
            state and stop reason, the learning steps'
            times (ms), the trials and samples not learned from, the late and skipped samples per
            trial; once cycles ran in real time, percentiles of the compute, CPU and device-wait
            times and of the jitter (us) and the late, missed and skipped counts; the LSL
            streams', the preflight's and the link's figures where there are any.
        """
        t = self.timing
        comp = np.asarray(t["compute_us"])
        cpu = np.asarray(t["cpu_us"])
        wait = np.asarray(t["device_wait_us"])
        late = np.asarray(t["lateness_us"])
        out = {
            "period_s": self.dt,
            "cycles": self.cycle,
            "realtime": self.realtime,
            # what the session ran on (Device.describe) and whose clock paced it
            "device": {**self._device_description(), "paced_by": "device" if self.paced else "loop"},
            "metrics_from": "true state (simulated device)"
            if self.truth_seen
            else "measurements (q'' from the measured rates)",
            "supervisor": self.supervisor.state,
            "stop_reason": self.supervisor.reason,
            "learning_ms": [round(v, 3) for v in self.learning_ms],
            "trials_not_learned": [e["trial"] for e in self.loop_events if e["event"] == "trial_not_learned"],
            "samples_not_learned": self.not_learned_samples,
            "late_samples_per_trial": self.late_samples,
            "skipped_samples_per_trial": self.skipped_samples,
            # cycles in which the device had taken no new sample (late_policy "device": the last
            # command again, the trial waiting for the device's clock)
            "device_stood_still": self.timing["waited"],
        }
        if comp.size:
            out.update(
                {
                    "compute_us": {
                        "p50": float(np.percentile(comp, 50)),
                        "p99": float(np.percentile(comp, 99)),
                        "max": float(comp.max()),
                    },
                    # the same, in this thread's CPU time: what the cycle costs, without the
                    # time the machine took the CPU away in the middle of it
                    "cpu_us": {
                        "p50": float(np.percentile(cpu, 50)),
                        "p99": float(np.percentile(cpu, 99)),
                        "max": float(cpu.max()),
                    },
                    # the wait for a device's sample that came late (before the cycle's compute)
                    "device_wait_us": {
                        "p50": float(np.percentile(wait, 50)),
                        "p99": float(np.percentile(wait, 99)),
                        "max": float(wait.max()),
                    },
                    "jitter_us": {
                        "std": float(late.std()),
                        "p99": float(np.percentile(late, 99)),
                        "max": float(late.max()),
                    },
                    # a deadline is missed when no command went out for it in its period: the cycle
                    # ran but its command left after the next deadline, or a late wake-up passed it;
                    # counted over every deadline of the wall clock (self.cycle), as the empty loop
                    # counts them. skipped_samples: the trial's samples a late wake-up (or, under
                    # late_policy "device", the device's clock) skipped
                    "late_cycles": t["late"],
                    "late_commands": t["missed"],
                    "skipped_samples": t["skipped"],
                    "deadlines_passed": t["passed"],
                    "missed_deadlines": t["missed"] + t["passed"],
                    "missed_fraction": (t["missed"] + t["passed"]) / max(1, self.cycle),
                }
            )
        if self.lsl_report is not None:
            out["lsl"] = self.lsl_report
        if self.preflight is not None:
            out["preflight_empty_loop"] = self.preflight
        link = getattr(self.device, "link_report", None)
        if link is not None:
            out["link"] = link()
        return out
