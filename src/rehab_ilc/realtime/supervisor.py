"""The safety supervisor: checked every cycle, before and after the law, independent of it.

States::

    RUNNING --(any check fails, e-stop)--> STOPPED --acknowledge()--> ARMED --resume()--> RUNNING

Checks, each cycle, on what the device measured and what the law commands:

* lost or stale sensor data (no measurement, or the same ``seq`` again) for
  ``safety.stale_cycles`` cycles in a row;
* the loop fell more than ``safety.max_skipped_samples`` samples behind the device in one
  late cycle (the trial's reference would jump ahead of the arm);
* the device reports its own safe state (watchdog or e-stop on the rig);
* joint angles outside ``[safety.joint_min, safety.joint_max]`` (rad), velocities above
  ``safety.max_velocity`` (rad/s), a pressure above ``safety.max_pressure`` (bar);
* the contact force above ``safety.max_contact_force`` (N): the protective stop,
  ``safety.force_stop`` = "hold" (hold the posture of that instant) or "vent";
* the angle, velocity and force limits on the measurement the law acts on and, where the
  device gives one (``Measurement.raw``: a simulated device and the rig do), on its fast
  channel too: the sensors before the quantisation and the low-pass of the measurement, so
  that a coarse quantum or a slow filter does not hide a limit (the measured force lags the
  true one by the filter's time constant);
* while a stop holds the posture, a contact force above ``safety.max_contact_force +
  safety.hold_force_margin`` (on either channel) turns the hold into a vent (event
  ``hold_vented``): holding against a patient who pushes must not let the force grow on;
* a measured angle, velocity, pressure or force that is NaN or infinite: the sensor cannot
  be trusted, nor a posture held from it (vent);
* the link's round trip (``Measurement.round_trip``, from the command number each sample
  echoes) above ``safety.max_round_trip`` (s) on :data:`ROUND_TRIP_SAMPLES` new samples in a
  row (vent);
* a non-finite command from the law;
* an e-stop requested by the user (``rehab-ilc rig stop``, Ctrl-C, :meth:`request_estop`).

A stop takes effect in the cycle that detects it: the command of that cycle is already the
stop's (hold or vent). After a stop nothing moves until an explicit, staged restart:
:meth:`acknowledge` (the operator has seen the event; the arm stays in its safe state), then
:meth:`resume` (the loop homes the arm slowly to the start posture before any trial). Every
stop, acknowledgement and resumption goes to ``events`` with its cycle and reason.
"""

from __future__ import annotations

import math

from . import packets

RUNNING, STOPPED, ARMED = "running", "stopped", "armed"
HOLD, VENT = "hold", "vent"
# new samples in a row whose round trip exceeds safety.max_round_trip before the link counts
# as too slow: one late sample (a pause of the machine) is not a slow link, a constant delay is
ROUND_TRIP_SAMPLES = 10


class Supervisor:
    def __init__(self, safety, log_event=None) -> None:
        self.safety = safety
        self.q_lo = [float(v) for v in safety.joint_min]
        self.q_hi = [float(v) for v in safety.joint_max]
        self.state = RUNNING
        self.action: str | None = None  # HOLD or VENT while stopped
        self.reason: str | None = None
        self.stale = 0
        self.slow = 0  # new samples in a row whose round trip exceeded safety.max_round_trip
        self.last_seq: int | None = None
        self.estop_requested: str | None = None  # the source of an e-stop requested
        self.events: list[dict] = []
        self._log_event = log_event

    # ---- events -------------------------------------------------------------------------
    def _event(self, cycle, trial, sample, event, detail, **extra) -> dict:
        e = {"cycle": int(cycle), "trial": int(trial), "sample": int(sample), "event": event, "detail": detail, **extra}
        self.events.append(e)
        if self._log_event is not None:
            self._log_event(e)
        return e

    def stop(self, cycle, trial, sample, reason: str, action: str = VENT, **extra) -> None:
        if self.state == STOPPED:
            return
        self.state, self.action, self.reason = STOPPED, action, reason
        self._event(cycle, trial, sample, "protective_stop", reason, action=action, **extra)

    def request_estop(self, source: str) -> None:
        """From a signal handler or another thread: the next check stops (vent).

        Parameters
        ----------
        source : str
            Who asked (a signal's name, ``rehab-ilc rig stop``, ...): named in the stop's reason.
        """
        self.estop_requested = source

    def acknowledge(self, cycle=0, by: str = "operator") -> None:
        if self.state != STOPPED:
            raise RuntimeError(f"acknowledge: the supervisor is {self.state}, not stopped")
        self.state = ARMED
        self._event(cycle, 0, 0, "acknowledged", f"stop acknowledged by {by}; the arm stays in its safe state")

    def resume(self, cycle=0) -> None:
        if self.state != ARMED:
            raise RuntimeError(f"resume: the supervisor is {self.state}; acknowledge the stop first")
        self.state, self.action, self.reason = RUNNING, None, None
        self.stale, self.slow, self.estop_requested = 0, 0, None
        self._event(cycle, 0, 0, "resumed", "staged restart: homing to the start posture before any trial")

    @property
    def running(self) -> bool:
        return self.state == RUNNING

    # ---- per-cycle checks -----------------------------------------------------------------
    # one piece: the stop conditions in their order of priority, each a return; the order is the safety rule
    def check_measurement(self, cycle, trial, sample, meas, skipped: int = 0) -> bool:
        """Before the law. False (and stopped) if the measurement may not be acted on.

        Parameters
        ----------
        cycle : int
            The loop's cycle, for the events.
        trial : int
            The trial (0 outside trials), for the events.
        sample : int
            The sample within the trial, for the events.
        meas : Measurement or None
            The device's sample (None: nothing measured); a repeated ``seq`` counts as stale.
        skipped : int, optional
            The samples the loop skipped to reach this one (a late cycle).

        Returns
        -------
        bool
            True when the law may act: on this sample, or (stale for fewer than
            ``safety.stale_cycles`` cycles) on the last good one. False when stopped, also when
            the supervisor was not running already.
        """
        if self.state != RUNNING:
            if self.action == HOLD:
                self._check_hold(cycle, trial, sample, meas)
            return False
        s = self.safety
        if self.estop_requested is not None:
            self.stop(cycle, trial, sample, f"emergency stop ({self.estop_requested})", VENT)
            return False
        if skipped > s.max_skipped_samples:
            self.stop(
                cycle,
                trial,
                sample,
                f"the loop fell {skipped} samples behind the device in one cycle "
                f"(safety.max_skipped_samples = {s.max_skipped_samples}): the reference would jump "
                f"ahead of the arm",
                VENT,
                skipped=int(skipped),
            )
            return False
        if meas is None or meas.seq == self.last_seq:
            self.stale += 1
            if self.stale >= s.stale_cycles:
                self.stop(cycle, trial, sample, f"sensor data lost or stale for {self.stale} cycles", VENT)
                return False
            return True  # act on the last good sample for now (the law holds its output)
        self.stale = 0
        self.last_seq = meas.seq
        if meas.flags & packets.F_ESTOP:
            self.stop(cycle, trial, sample, "the device reports an emergency stop", VENT)
            return False
        if meas.flags & packets.F_WATCHDOG:
            self.stop(cycle, trial, sample, "the device's watchdog vented the muscles", VENT)
            return False
        if meas.flags & packets.F_LIMIT:
            # the rig vented and latched on the limits it enforces (its own, or the session's
            # within them): the arm no longer follows commands
            self.stop(
                cycle,
                trial,
                sample,
                "the device vented on the limits it enforces and latched (its event log names which; "
                "rig reset to clear)",
                VENT,
            )
            return False
        if not self._round_trip(cycle, trial, sample, meas):
            return False
        q, qd, p, f = meas.q.tolist(), meas.qd.tolist(), meas.pressure.tolist(), meas.force.tolist()
        # plain floats throughout: a few numpy calls here would cost more than the law.
        # Non-finite readings first, each explicitly: a NaN fails every comparison, so a range
        # check alone would catch it only if written the one right way round; and a sensor
        # that reads NaN or inf cannot be trusted for the posture a hold would keep (vent).
        # One chained test per cycle; which reading failed is looked up only then
        isfinite = math.isfinite
        if not (
            isfinite(q[0])
            and isfinite(q[1])
            and isfinite(qd[0])
            and isfinite(qd[1])
            and isfinite(p[0])
            and isfinite(p[1])
            and isfinite(p[2])
            and isfinite(p[3])
            and isfinite(f[0])
            and isfinite(f[1])
        ):
            return self._sensor_fault(cycle, trial, sample, q, qd, p, f)
        if not self._joint_limits(cycle, trial, sample, q, qd, ""):
            return False
        for c in range(4):
            if not p[c] <= s.max_pressure:
                self.stop(
                    cycle,
                    trial,
                    sample,
                    f"pressure {p[c]:.4g} bar of muscle group {c + 1} above safety.max_pressure = {s.max_pressure:g}",
                    VENT,
                )
                return False
        if not self._force_limit(cycle, trial, sample, f, ""):
            return False
        raw = meas.raw
        if raw is not None:
            r = raw.tolist()
            if not all(isfinite(v) for v in r):
                return self._sensor_fault(cycle, trial, sample, r[0:2], r[2:4], p, r[4:6], " (raw channel)")
            channel = " (raw channel)"
            if not (
                self._joint_limits(cycle, trial, sample, r[0:2], r[2:4], channel)
                and self._force_limit(cycle, trial, sample, r[4:6], channel)
            ):
                return False
        return True

    def _joint_limits(self, cycle, trial, sample, q, qd, channel: str) -> bool:
        """The joint and velocity limits on one channel's readings (plain floats); stops and
        returns False on the first broken, named with ``channel``."""
        s = self.safety
        for j in range(2):
            if not (self.q_lo[j] <= q[j] <= self.q_hi[j]):
                self.stop(
                    cycle,
                    trial,
                    sample,
                    f"joint {j + 1} angle {q[j]:.4g} rad{channel} outside "
                    f"[{self.q_lo[j]:g}, {self.q_hi[j]:g}] (safety.joint_min/joint_max)",
                    HOLD,
                    joint=j + 1,
                )
                return False
            if not abs(qd[j]) <= s.max_velocity:
                self.stop(
                    cycle,
                    trial,
                    sample,
                    f"joint {j + 1} velocity {qd[j]:.4g} rad/s{channel} above safety.max_velocity = {s.max_velocity:g}",
                    VENT,
                    joint=j + 1,
                )
                return False
        return True

    def _force_limit(self, cycle, trial, sample, f, channel: str) -> bool:
        """The contact force limit on one channel's reading (its magnitude); stops (with
        ``safety.force_stop``) and returns False above it."""
        s = self.safety
        fn = math.hypot(f[0], f[1])
        if not fn <= s.max_contact_force:
            self.stop(
                cycle,
                trial,
                sample,
                f"contact force {fn:.4g} N{channel} above safety.max_contact_force = {s.max_contact_force:g}",
                s.force_stop,
                force=float(fn),
            )
            return False
        return True

    def _check_hold(self, cycle, trial, sample, meas) -> None:
        """While a stop holds the posture: a contact force (measured or raw) above
        ``safety.max_contact_force + safety.hold_force_margin``, or a non-finite one, turns the
        hold into a vent, with an event."""
        if meas is None:
            return
        s = self.safety
        bound = s.max_contact_force + s.hold_force_margin
        fm = math.hypot(float(meas.force[0]), float(meas.force[1]))
        fr = 0.0 if meas.raw is None else math.hypot(float(meas.raw[4]), float(meas.raw[5]))
        # each channel on its own: max() would drop a NaN (max(15.0, nan) is 15.0)
        if not (fm <= bound and fr <= bound):  # a NaN vents too
            fn, channel = (fm, "") if not fm <= bound else (fr, " (raw channel)")
            self.action = VENT
            self._event(
                cycle,
                trial,
                sample,
                "hold_vented",
                f"contact force {fn:.4g} N above safety.max_contact_force + safety.hold_force_margin = {bound:g} "
                f"while holding{channel}: vented",
                action=VENT,
                force=str(fn) if not math.isfinite(fn) else float(fn),
            )

    def _round_trip(self, cycle, trial, sample, meas) -> bool:
        """The link's round trip (``Measurement.round_trip``: from sending a command to reading
        the sample that echoes it) above ``safety.max_round_trip`` on :data:`ROUND_TRIP_SAMPLES`
        new samples in a row: stop (vent: the loop would act on the arm too late, the hold law
        as much as the trial's). False when stopped; a round trip not known (NaN) passes."""
        rt = getattr(meas, "round_trip", math.nan)
        bound = self.safety.max_round_trip
        if not rt > bound:
            self.slow = 0
            return True
        self.slow += 1
        if self.slow < ROUND_TRIP_SAMPLES:
            return True
        self.stop(
            cycle,
            trial,
            sample,
            f"the link's round trip {rt * 1e3:.1f} ms above safety.max_round_trip = {bound * 1e3:g} ms on "
            f"{self.slow} samples in a row: the loop would act on the arm too late",
            VENT,
            round_trip=float(rt),
        )
        return False

    def _sensor_fault(self, cycle, trial, sample, q, qd, p, f, channel: str = "") -> bool:
        """Stop (vent) on the first non-finite reading, named with its index and value (and
        ``channel``); returns False, for :meth:`check_measurement` to return."""
        readings = (
            [(f"joint {j + 1} angle", q[j], "rad", {"joint": j + 1}) for j in range(2)]
            + [(f"joint {j + 1} velocity", qd[j], "rad/s", {"joint": j + 1}) for j in range(2)]
            + [(f"muscle group {c + 1} pressure", p[c], "bar", {"muscle_group": c + 1}) for c in range(4)]
            + [(f"contact force axis {ax}", f[a], "N", {"axis": ax}) for a, ax in enumerate("xy")]
        )
        for quantity, value, unit, extra in readings:
            if not math.isfinite(value):
                what = "not a number" if math.isnan(value) else "infinite"
                # the value as text in the event: strict JSON (events.jsonl, summary.json) has no NaN or inf
                self.stop(
                    cycle,
                    trial,
                    sample,
                    f"{quantity} {value} {unit}{channel} is {what}: sensor fault",
                    VENT,
                    value=str(value),
                    **extra,
                )
                return False
        # not reached (the caller found a non-finite reading); a supervisor stops rather than raises
        self.stop(cycle, trial, sample, "a non-finite reading: sensor fault", VENT)
        return False

    def check_command(self, cycle, trial, sample, values) -> bool:
        """After the law: a non-finite command stops (vent).

        Parameters
        ----------
        cycle : int
            The loop's cycle, for the events.
        trial : int
            The trial (0 outside trials), for the events.
        sample : int
            The sample within the trial, for the events.
        values : numpy.ndarray or sequence of float
            The command's values (torques N m, or valve pressures bar).

        Returns
        -------
        bool
            True when the command may go out; False when stopped (also when the supervisor was
            not running already).
        """
        if self.state != RUNNING:
            return False
        if not all(math.isfinite(v) for v in (values.tolist() if hasattr(values, "tolist") else values)):
            self.stop(cycle, trial, sample, "non-finite controller output", VENT)
            return False
        return True
