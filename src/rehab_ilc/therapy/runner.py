"""A therapy session: the protocol's phases run in order by one state machine, into the record.

:class:`TherapyRunner` runs a :class:`~rehab_ilc.therapy.protocol.Protocol` for one patient,
session after session. Each phase becomes trials of the compiled session step on a device:
in simulation the patient's limb is simulated (:class:`SimulatedPatient` changes from day to
day), on the rig the same trials run through the real-time loop. Every repetition is
assessed (:mod:`rehab_ilc.analysis.assessment`) and written to the patient record
(:class:`~rehab_ilc.therapy.record.Record`) as it completes, so an interrupted session keeps
every finished repetition.

The phases:

- ``zero_force_sensor``: the arm held at the rest posture; the measured force's mean is the
  sensor's offset, taken off every force the session assesses.
- ``prom_check``: each joint moved slowly (a minimum-jerk move, the other joint held) from the
  rest posture towards each of its therapist limits, cut when the contact force reaches the
  threshold; the angles reached are the passive range of motion. The torque the limb exerts
  on the arm during the moves (the arm's inverse dynamics less the torque applied) is fitted
  by least squares to a stiffness and a damping per joint
  (:func:`~rehab_ilc.analysis.assessment.passive_impedance`): the calibration.
- ``warm_up``, ``exercise``, ``cool_down``: repetitions of the exercise, centred in the range
  of motion and scaled to a fraction of it; the controller learns from repetition to
  repetition. An exercise block starts from the learned state (theta, u_ff) of the last block
  of the same exercise, in this session or, when the protocol carries learning and the
  calibration finds the patient's stiffness within the tolerance of the stored one, the last
  session's; otherwise cold. A warm-up and a cool-down start from the same state on their own
  range, and keep nothing of what they learn. Progression widens or narrows the range after
  each block.
"""

from __future__ import annotations

import math
import threading
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .protocol import Exercise, PromCheck, Protocol, StretchTest, ZeroForceSensor, exercise_trajectory
from .record import RecordError

if TYPE_CHECKING:
    from ..io.config import Config
    from ..simulation.result import SessionResult
    from .record import Record


def calibration_move(cfg: Config, start, goal, duration: float, **changes: Any) -> Config:
    """One move of the calibration phases (the force sensor's zeroing, the range-of-motion
    moves, the stretch test): a minimum-jerk path from ``start`` to ``goal`` (rad) in
    ``duration`` (s), one trial, under a PID position loop with the arm's ``calibration.kp`` /
    ``ki`` / ``kd``, its integral taking up the arm's weight.

    Parameters
    ----------
    cfg : Config
        The session's configuration.
    start, goal : sequence of float
        The joint angles the move starts and ends at (rad).
    duration : float
        The move's duration (s).
    **changes
        Further dotted overrides (a force threshold, ...).

    Returns
    -------
    Config
        ``cfg`` with the move, the loop and ``changes``.
    """
    c = cfg.calibration
    return cfg.replace(
        **{
            "trajectory": {"kind": "minimum_jerk", "start": list(start), "goal": list(goal), "duration": duration},
            "controller.kind": "pid",
            "controller.kp": list(c.kp),
            "controller.ki": list(c.ki),
            "controller.kd": list(c.kd),
            "controller.q_filter_cutoff": None,
            "simulation.iterations": 1,
            **changes,
        }
    )


def _limits(protocol: Protocol, base: Config) -> dict[str, Any]:
    """The protocol's therapist limits as overrides of ``base`` (a force or speed limit only
    lowers the configuration's)."""
    lim = protocol.limits
    changes: dict[str, Any] = {}
    if lim.max_contact_force is not None:
        changes["safety.max_contact_force"] = min(lim.max_contact_force, base.safety.max_contact_force)
    if lim.joint_min is not None:
        changes["safety.joint_min"] = lim.joint_min
    if lim.joint_max is not None:
        changes["safety.joint_max"] = lim.joint_max
    if lim.max_velocity is not None:
        changes["safety.max_velocity"] = min(lim.max_velocity, base.safety.max_velocity)
    return changes


def check_calibration(protocol: Protocol, cfg: Config) -> None:
    """Refuse a protocol whose calibration phases' position loop its arm cannot carry
    (:func:`check_position_loop` between the protocol's joint limits), before anything is
    opened or moves; a protocol without calibration phases passes.

    Parameters
    ----------
    protocol : Protocol
        The protocol.
    cfg : Config
        Its configuration (:func:`protocol_config`).

    Raises
    ------
    ConfigError
        As :func:`check_position_loop`.
    """
    if any(isinstance(p, (ZeroForceSensor, PromCheck, StretchTest)) for p in protocol.phases):
        check_position_loop(cfg.replace(**{"patient.enabled": True, **_limits(protocol, cfg)}))


def check_position_loop(cfg: Config) -> None:
    """Refuse ``calibration.kp`` / ``ki`` / ``kd`` that the sampled loop cannot carry, before a
    session starts: the stability check of the calibration phases' PID loop over a sweep of
    each joint across the session's joint limits (the inertia it drives changes with the
    elbow angle).

    Parameters
    ----------
    cfg : Config
        The session's configuration.

    Raises
    ------
    ConfigError
        The loop's spectral radius is 1 or more somewhere on the sweep; the message names the
        keys, the gains and the radius.
    """
    from ..control.stability import check_stability, loop_refusal
    from ..io.config import ConfigError
    from ..trajectories import build_trajectory

    sweep = calibration_move(cfg, cfg.safety.joint_min, cfg.safety.joint_max, 1.0)
    traj = build_trajectory(sweep.trajectory, sweep.simulation.dt)
    report = check_stability(sweep, traj, sweep.arm_model(), mode="off")
    if not report.stable:
        c = cfg.calibration
        raise ConfigError(
            loop_refusal(
                "calibration.kp / ki / kd",
                "the position loop of the calibration phases",
                cfg,
                (c.kp, c.ki, c.kd),
                "between the joint limits",
                report.spectral_radius,
                "lower them (K_D first)",
            )
        )


# how far towards the therapist's joint limit a range-of-motion move goes (the supervisor stops
# the arm at the limit itself)
PROM_REACH = 0.85


@dataclass(frozen=True)
class SimulatedPatient:
    """A simulated patient who changes from day to day: on session ``s`` (1-based) the passive
    stiffness and the spasticity gain are the first day's times ``(1 - rate)^(s - 1)``, each
    times ``1 + noise N(0, 1)`` (seeded by the patient's ID and the session), so the range of
    motion a force threshold allows widens as they fall. ``stiffness`` N m/rad per joint,
    ``spasticity_gain`` N m s/rad above ``spasticity_threshold`` rad/s."""

    stiffness: tuple[float, float] = (8.0, 6.0)
    spasticity_gain: float = 0.8
    spasticity_threshold: float = 2.5
    voluntary_amplitude: tuple[float, float] = (0.0, 0.0)
    rate: float = 0.08
    noise: float = 0.02
    seed: int = 0

    def day(self, session: int) -> dict[str, Any]:
        """The ``patient.*`` config keys of session ``session``.

        Parameters
        ----------
        session : int
            The session's number, 1-based (the first day is 1).

        Returns
        -------
        dict
            Dotted ``patient.*`` key -> value: ``enabled``, ``stiffness`` (N m/rad, per joint),
            ``spasticity_gain`` (N m s/rad), ``spasticity_threshold`` (rad/s) and
            ``voluntary_amplitude``, the stiffness and gain no lower than 0.
        """
        rng = np.random.default_rng([self.seed, session])
        fall = (1.0 - self.rate) ** (session - 1)
        k = np.asarray(self.stiffness) * fall * (1.0 + self.noise * rng.standard_normal(2))
        spas = self.spasticity_gain * fall * (1.0 + self.noise * rng.standard_normal())
        return {
            "patient.enabled": True,
            "patient.stiffness": [float(v) for v in np.maximum(k, 0.0)],
            "patient.spasticity_gain": float(max(spas, 0.0)),
            "patient.spasticity_threshold": float(self.spasticity_threshold),
            "patient.voluntary_amplitude": [float(v) for v in self.voluntary_amplitude],
        }

    def to_dict(self) -> dict[str, Any]:
        """As plain data (what the record's patient notes hold).

        Returns
        -------
        dict
            Every field by name, tuples as lists.
        """
        return {
            "stiffness": list(self.stiffness),
            "spasticity_gain": self.spasticity_gain,
            "spasticity_threshold": self.spasticity_threshold,
            "voluntary_amplitude": list(self.voluntary_amplitude),
            "rate": self.rate,
            "noise": self.noise,
            "seed": self.seed,
        }

    @classmethod
    def for_patient(cls, patient_id: str, **over: Any) -> SimulatedPatient:
        """The simulated patient of ``patient_id`` (its seed from the ID).

        Parameters
        ----------
        patient_id : str
            The patient's ID; its CRC-32 is the seed.
        **over : Any
            Other fields of :class:`SimulatedPatient` (``stiffness``, ``rate``, ...) instead of
            their defaults.

        Returns
        -------
        SimulatedPatient
            The simulated patient.
        """
        return cls(seed=zlib.crc32(patient_id.encode()), **over)


@dataclass
class Block:
    """One phase's trials as they ran: the result, and the learned state after its last trial."""

    result: SessionResult
    theta: np.ndarray | None
    u_ff: np.ndarray | None


def _start_from(mem: Any, learned: tuple | None) -> None:
    """Start ``mem`` (a :class:`~rehab_ilc.simulation.member.Member`) from ``learned`` ``(theta,
    u_ff)``: each taken when it fits this exercise's grid, zeros otherwise (and without one)."""
    if learned is None:
        return
    theta, u_ff = learned
    if theta is not None and theta.shape == (mem.n, mem.m):
        mem.theta_prev = np.array(theta)
    if u_ff is not None and u_ff.shape == (mem.n, 2):
        mem.u_ff = np.array(u_ff)


def _recorded(log: Any) -> int:
    """How many samples of a trial's log hold numbers: all of them, or up to where the trial was
    cut (the rest of a cut trial's log is not a number)."""
    valid = np.ones(len(log.q), dtype=bool)
    for a in (log.q, log.qd, log.qdd, log.tau):
        valid &= np.isfinite(a).all(axis=1)
    return len(valid) if valid.all() else int(np.argmin(valid))


class SimulationBackend:
    """Phases' trials in simulation: each block a session of the compiled step (the same as
    ``simulate``), started from a given learned state."""

    simulated = True

    def run(
        self, cfg: Config, learned: tuple | None, on_trial: Callable[..., None] | None = None, limits=None
    ) -> Block:
        """Trials of ``cfg`` (``simulation.iterations`` of them) from a learned state.

        Parameters
        ----------
        cfg : Config
            The block's validated configuration.
        learned : tuple or None
            ``(theta, u_ff)`` to start from, each taken when it fits the exercise's grid; None:
            zeros.
        on_trial : callable, optional
            ``on_trial(k, log, metrics)`` after each trial (``log`` its
            :class:`~rehab_ilc.simulation.result.TrialLog`, None when not kept; ``metrics`` None
            for a trial that diverged).
        limits : optional
            What a rig would be asked to hold (no rig here: unused).

        Returns
        -------
        Block
            The block's result and the learned state (theta, u_ff) after its last trial.
        """
        from ..simulation.batch import run_members
        from ..simulation.member import Member

        mem = Member(cfg)
        _start_from(mem, learned)

        def progress(k, metrics):
            if on_trial is not None:
                log = next((t for t in reversed(mem.result.trials) if t.k == k), None)
                on_trial(k, log, metrics)

        run_members([mem], progress=progress)
        return Block(mem.result, np.array(mem.theta_prev) if mem.has_theta else None, np.array(mem.u_ff))


class RigBackend:
    """Phases' trials through the real-time loop (:class:`~rehab_ilc.realtime.loop.RealtimeSession`),
    each block one real-time session behind the safety supervisor: against the rig at ``url``, or
    against ``device(cfg)`` when given. The patient is the rig's: the rig must run the protocol's
    preset and ``set`` (its handshake refuses another arm or patient). A range-of-motion move ends
    at the supervisor's stop on the force threshold, as it does in simulation; any other stop ends
    the session (interrupted, with every finished repetition recorded).

    Parameters
    ----------
    url : str, optional
        The arm's address, as ``rig run --rig`` takes it (:mod:`rehab_ilc.realtime.backends`):
        ``udp://127.0.0.1:PORT``, ``daq://127.0.0.1:PORT``, ``daq://local``.
    key_file : str, optional
        The rig's key; default where ``rig serve`` put it.
    device : callable, optional
        ``device(cfg)`` -> the device a block runs on, used instead of ``url`` (a
        :class:`~rehab_ilc.realtime.device.SimulatedDevice`, say).
    realtime : bool, optional
        True (the default): the cycles keep the control period; False runs them back to back
        (with a simulated ``device``).

    Raises
    ------
    ValueError
        Neither ``url`` nor ``device`` is given.
    """

    simulated = False

    def __init__(
        self,
        url: str | None = None,
        key_file: str | None = None,
        device: Callable[[Config], Any] | None = None,
        realtime: bool = True,
    ):
        if url is None and device is None:
            raise ValueError("RigBackend: give the rig's url or a device")
        self.url, self.key_file, self.make, self.realtime = url, key_file, device, realtime
        self._active: Any = None  # the real-time session running a block
        self._stop_reason: str | None = None

    def request_stop(self, reason: str) -> None:
        """From another thread: stop the arm at the next cycle (the supervisor's e-stop: vent),
        and every block after this one at its first cycle.

        Parameters
        ----------
        reason : str
            Why, as the supervisor's e-stop records it.
        """
        self._stop_reason = reason
        active = self._active
        if active is not None:
            active.supervisor.request_estop(reason)

    def clear_stop(self) -> None:
        """Forget a stop asked for: a new session's blocks run."""
        self._stop_reason = None

    def run(
        self, cfg: Config, learned: tuple | None, on_trial: Callable[..., None] | None = None, limits=None
    ) -> Block:
        """As :meth:`SimulationBackend.run`, in real time on the rig.

        Parameters
        ----------
        cfg : Config
            The block's validated configuration.
        learned : tuple or None
            ``(theta, u_ff)`` to start from, each taken when it fits the exercise's grid; None:
            zeros.
        on_trial : callable, optional
            ``on_trial(k, log, metrics)`` after each trial (``metrics`` None for a trial that
            diverged).
        limits : optional
            A ``[safety]`` section: the limits the rig at ``url`` is asked to hold for the block
            (default ``cfg.safety``).

        Returns
        -------
        Block
            The block's result and the learned state (theta, u_ff) after its last trial.

        Raises
        ------
        RigStopped
            The supervisor stopped the arm (other than a range-of-motion move's stop on the
            force threshold), or the device failed (latched, gone, never answered).
        """
        from ..realtime.backends import open_device
        from ..realtime.device import DeviceError
        from ..realtime.loop import RealtimeSession

        if self.make is not None:
            device = self.make(cfg)
        else:
            assert self.url is not None  # the constructor asks for one of the two
            device = open_device(self.url, cfg, key_file=self.key_file, limits=limits)
        holder: dict[str, Any] = {}

        def progress(k, metrics):
            if on_trial is not None:
                mem = holder["session"].mem
                log = next((t for t in reversed(mem.result.trials) if t.k == k), None)
                on_trial(k, log, metrics)

        session = RealtimeSession(cfg, device, realtime=self.realtime, progress=progress)
        holder["session"] = session
        mem = session.mem
        _start_from(mem, learned)
        self._active = session
        try:
            if self._stop_reason is not None:  # asked to stop between two blocks
                session.supervisor.request_estop(self._stop_reason)
            result = session.run()
        except DeviceError as err:  # a rig latched by the phase before, gone, or that never answered
            raise RigStopped(str(err)) from None
        finally:
            self._active = None
        rt = result.realtime or {}
        # a range-of-motion move (one trial) ends at the supervisor's stop on the force threshold
        force_stop = any("contact force" in str(e.get("detail", "")) for e in result.events)
        if rt.get("supervisor") not in (None, "running") and not (cfg.simulation.iterations == 1 and force_stop):
            raise RigStopped(f"the supervisor stopped the arm: {rt.get('stop_reason')}")
        return Block(result, np.array(mem.theta_prev) if mem.has_theta else None, np.array(mem.u_ff))


class RigStopped(RuntimeError):
    """The supervisor stopped the arm during a phase, or the rig could not run the phase (latched
    by the phase before, gone, never answered): the session ends there."""


class Terminated(BaseException):
    """A signal ended the session (SIGTERM, SIGINT): raised by the command's signal handler.

    A ``BaseException``, as ``KeyboardInterrupt`` is, so that no ``except Exception`` on the way
    swallows it; not a ``KeyboardInterrupt``, which the real-time loop takes as an e-stop and
    returns from (its ``finally`` still vents the arm on the way out).

    Parameters
    ----------
    signum : int
        The signal's number.
    name : str
        The signal's name (``"SIGTERM"``, ``"SIGINT"``), also the exception's message.
    """

    def __init__(self, signum: int, name: str):
        super().__init__(name)
        self.signum, self.name = signum, name


def terminated_by_signals():
    """While the block runs (sessions), SIGTERM (a service manager, a closed terminal) and
    SIGINT (Ctrl-C) raise :class:`Terminated` in the main thread, so that the runner marks the
    session interrupted with everything it finished; a second signal while that is being done
    is ignored, and so are both afterwards, so that the closing is not cut short
    (:func:`~rehab_ilc.realtime.operator.stop_signals`).

    Returns
    -------
    contextlib.AbstractContextManager
        The context manager to run the sessions in; it yields the list of the signals caught.
    """
    import signal

    from ..realtime.operator import stop_signals
    from .record import defer_or_raise

    def on_signal(signum, caught):
        if len(caught) == 1:  # raised now, or at the end of the record's transaction in progress
            defer_or_raise(Terminated(signum, signal.Signals(signum).name))

    return stop_signals(on_signal)


class LeaseLost(RecordError):
    """The running session is no longer running in the record (another process found its lease
    expired and marked it interrupted): this process stops it at once and writes nothing more."""


class _Lease:
    """Renews a running session's lease every ``every`` seconds from a thread of its own, so that
    a phase that writes nothing for a while (a kernel compiling, a long rest) keeps it; stops when
    the session ends. A renewal that fails (the record busy) is tried again at the next tick; one
    that finds the session no longer running stops renewing (``lost``) and calls ``on_lost()``
    (the rig's e-stop: the arm stops at the next cycle, not at the next write)."""

    def __init__(
        self, record: Record, session_id: int, lease: float, every: float, on_lost: Callable[[], None] | None = None
    ):
        self.record, self.session_id, self.lease, self.every = record, session_id, lease, every
        self.on_lost = on_lost
        self.lost = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"lease of session {session_id}", daemon=True)

    def _run(self) -> None:
        from .record import RecordError

        while not self._stop.wait(self.every):
            try:
                if not self.record.renew(self.session_id, self.lease):
                    self.lost = True
                    if self.on_lost is not None:
                        self.on_lost()
                    return
            except RecordError:
                continue

    def __enter__(self) -> _Lease:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


@dataclass
class SessionOutcome:
    """What one session did: its record id and number, the range of motion and calibration it
    measured, how each block started (warm or cold), the final range fraction and its events."""

    session_id: int
    number: int
    prom: list[list[float]] = field(default_factory=list)
    stiffness: list[float] = field(default_factory=list)
    damping: list[float] = field(default_factory=list)
    spasticity: list[float] | None = None
    spasticity_threshold: list[float] | None = None
    starts: list[str] = field(default_factory=list)
    range_fraction: float = 0.0
    repetitions: int = 0
    events: int = 0
    first_residual: float | None = None
    last_residual: float | None = None
    summary: dict[str, Any] = field(default_factory=dict)


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def protocol_config(protocol: Protocol) -> Config:
    """The validated config a protocol runs with: its preset and ``set``.

    Parameters
    ----------
    protocol : Protocol
        The protocol.

    Returns
    -------
    Config
        The preset with the protocol's ``set`` overrides applied, validated, its calibration
        phases' position loop checked (:func:`check_calibration`).

    Raises
    ------
    ConfigError
        A :class:`~rehab_ilc.io.config.ConfigError` naming the field that is not valid.
    """
    from ..io.config import load_config

    cfg = load_config(preset=protocol.preset, overrides=[f"{k}={_toml(v)}" for k, v in protocol.set.items()])
    check_calibration(protocol, cfg)
    return cfg


class TherapyRunner:
    """Run sessions of ``protocol`` for ``patient_id`` into ``record`` on ``device``.

    Parameters
    ----------
    protocol : Protocol
        The protocol.
    protocol_text : str
        The protocol's TOML (kept in the record).
    record : Record
        The patient record.
    patient_id : str
        The patient.
    device : SimulationBackend or a rig device
        Where the trials run.
    patient : SimulatedPatient, optional
        The simulated patient (with the simulated device).
    progress : callable, optional
        ``progress(event, info)``: ``"phase"``, ``"repetition"`` (with its metrics), ``"session"``.
    lease, renew_every : float
        The running session's lease and how often it is renewed (s): :data:`~rehab_ilc.therapy.record.LEASE`,
        :data:`~rehab_ilc.therapy.record.RENEW_EVERY`.

    Attributes
    ----------
    current : tuple of int or None
        ``(session_id, number)`` of the session running, or of the last one started.

    Raises
    ------
    ConfigError
        The protocol's configuration is not valid, its calibration phases' position loop
        (``calibration.*``) is one the sampled loop cannot carry, or (on the simulated backend,
        whose trials are compiled) its angles come from IMUs.
    """

    def __init__(
        self,
        protocol: Protocol,
        protocol_text: str,
        record: Record,
        patient_id: str,
        device: Any,
        patient: SimulatedPatient | None = None,
        progress: Callable[[str, dict], None] | None = None,
        lease: float | None = None,
        renew_every: float | None = None,
    ):
        from .record import LEASE, RENEW_EVERY

        self.protocol, self.text, self.record, self.patient_id = protocol, protocol_text, record, patient_id
        self.device, self.patient, self.progress = device, patient, progress
        self.lease = LEASE if lease is None else float(lease)
        self.renew_every = RENEW_EVERY if renew_every is None else float(renew_every)
        self.current: tuple[int, int] | None = None
        self._lease: _Lease | None = None
        self.base = protocol_config(protocol)  # its calibration loop checked too
        if getattr(device, "simulated", False):  # compiled trials: IMU angles need the loop
            from ..simulation.batch import refuse_imu

            refuse_imu(self.base)
        self.record.add_patient(patient_id, {"simulated": patient.to_dict()} if patient is not None else {})

    # ------------------------------------------------------------------ configs

    def _day_config(self, number: int) -> Config:
        changes: dict[str, Any] = {"simulation.keep_trials": "all", "patient.enabled": True}
        changes.update(_limits(self.protocol, self.base))
        if self.patient is not None:
            changes.update(self.patient.day(number))
        return self.base.replace(**changes)

    def _emit(self, event: str, info: dict) -> None:
        if self.progress is not None:
            self.progress(event, info)

    # ------------------------------------------------------------------ a session

    def run_session(self) -> SessionOutcome:
        """One session of the protocol: the next session number of the patient.

        Once the session has started, any error or stop marks it interrupted in the record (with
        every finished repetition) and is raised again.

        Returns
        -------
        SessionOutcome
            What the session did: its ID and number, the range of motion and calibration, how
            each block started, the final range fraction and the session's summary.

        Raises
        ------
        SessionRunning
            The patient has a session running in another process.
        LeaseLost
            Another process marked this session interrupted (its lease expired).
        RigStopped
            The supervisor stopped the arm, or the rig could not run a phase.
        Terminated
            A signal ended the session (under :func:`terminated_by_signals`).
        """
        rec = self.record
        prior = rec.sessions(self.patient_id)
        number = len(prior) + 1
        cfg = self._day_config(number)
        session_id = rec.start_session(
            self.patient_id, self.protocol.name, self.text, self.device.simulated, _plain(cfg.to_dict()), self.lease
        )
        self.current = (session_id, number)
        if hasattr(self.device, "clear_stop"):
            self.device.clear_stop()

        def on_lost() -> None:
            if hasattr(self.device, "request_stop"):
                self.device.request_stop(f"session {number} of the record is no longer running: its lease was lost")

        with _Lease(rec, session_id, self.lease, self.renew_every, on_lost) as lease:
            self._lease = lease
            try:
                return self._session(session_id, number, cfg, prior)
            finally:
                self._lease = None

    def _check_lease(self) -> None:
        """Stop here when the running session's lease was lost (another process took the session
        for dead and marked it interrupted): nothing more is driven or written."""
        lease = self._lease
        if lease is not None and lease.lost:
            assert self.current is not None
            session_id, number = self.current
            raise LeaseLost(
                f"--db {self.record.url}: session {number} of patient {self.patient_id} was marked interrupted by "
                f"another process (its lease expired: this process did not renew it within {self.lease:g} s); "
                "stopped here, with every finished repetition recorded"
            )

    def _run(
        self, cfg: Config, learned: tuple | None, on_trial: Callable[..., None] | None = None, limits=None
    ) -> Block:
        """``self.device.run`` with the lease checked before the block, after each trial and after
        the block (a block the rig's e-stop cut because the lease was lost ends as :class:`LeaseLost`);
        ``limits`` what the rig is asked to hold (default: ``cfg.safety``)."""
        self._check_lease()

        def checked(k, log, metrics):
            self._check_lease()
            if on_trial is not None:
                on_trial(k, log, metrics)

        try:
            block = self.device.run(cfg, learned, checked, limits)
        except RigStopped:
            self._check_lease()
            raise
        self._check_lease()
        return block

    def _session(self, session_id: int, number: int, cfg: Config, prior: list[dict[str, Any]]) -> SessionOutcome:
        from .record import RecordError

        rec = self.record
        out = SessionOutcome(session_id, number)
        last = next((s for s in reversed(prior) if s.get("summary")), None)
        fraction = None if last is None else (last["summary"] or {}).get("range_fraction")
        state = _SessionState(cfg=cfg, offset=np.zeros(2), fraction=fraction)
        try:
            for index, (phase, name) in enumerate(zip(self.protocol.phases, self.protocol.phase_names(), strict=True)):
                phase_id = rec.start_phase(session_id, index, name, phase.kind)
                self._emit("phase", {"session": number, "index": index, "name": name, "kind": phase.kind})
                if isinstance(phase, ZeroForceSensor):
                    summary = self._zero_force(phase, state)
                elif isinstance(phase, PromCheck):
                    summary = self._prom_check(phase, state, phase_id, session_id, out)
                elif isinstance(phase, StretchTest):
                    summary = self._stretch_test(phase, state, phase_id, out)
                else:
                    summary = self._exercise(phase, name, state, phase_id, session_id, out)
                rec.end_phase(phase_id, _plain(summary))
        except BaseException as err:
            reason = f"{err.name}: the process was asked to stop" if isinstance(err, Terminated) else f"{err}"
            try:
                rec.interrupted(session_id, f"{type(err).__name__}: {reason}"[:500])
            except RecordError:
                # the record cannot be written (locked, gone, read-only) or the session was ended
                # meanwhile: its lease runs out and the next opening marks it
                pass
            raise
        out.range_fraction = state.fraction if state.fraction is not None else 0.0
        out.summary = _plain(
            {
                "prom_min": state.prom[0] if state.prom else None,
                "prom_max": state.prom[1] if state.prom else None,
                "stiffness": out.stiffness,
                "damping": out.damping,
                "spasticity_gain": out.spasticity,
                "spasticity_threshold": out.spasticity_threshold,
                "simulated_stiffness": cfg.patient.stiffness if self.device.simulated else None,
                "simulated_spasticity_gain": cfg.patient.spasticity_gain if self.device.simulated else None,
                "simulated_spasticity_threshold": cfg.patient.spasticity_threshold if self.device.simulated else None,
                "range_fraction": out.range_fraction,
                "starts": out.starts,
                "repetitions": out.repetitions,
                "first_residual": out.first_residual,
                "last_residual": out.last_residual,
            }
        )
        rec.end_session(session_id, "completed", out.summary)
        self._emit("session", {"session": number, **out.summary})
        return out

    # ------------------------------------------------------------------ phases

    def _hold(self, cfg: Config, duration: float) -> Config:
        return calibration_move(cfg, cfg.patient.rest_posture, cfg.patient.rest_posture, duration)

    def _zero_force(self, phase: ZeroForceSensor, state: _SessionState) -> dict:
        block = self._run(self._hold(state.cfg, phase.duration), None)
        log = block.result.trials[-1]
        # the arm still at the rest posture (the loop's integral has taken up its weight by the
        # second half) and the limb at rest: what the sensor reads there is its offset
        state.offset = np.mean(log.force_meas[len(log.force_meas) // 2 :], axis=0)
        return {"force_offset": state.offset}

    def _prom_check(self, phase: PromCheck, state: _SessionState, phase_id: int, session_id: int, out) -> dict:
        """The passive range of motion: each joint moved slowly from the rest posture towards
        each limit until the contact force reaches the threshold (:func:`_prom_move`), each
        move recorded as a repetition; the limb's passive stiffness, damping and inertia fitted
        to the torque it exerted over the moves (:func:`_passive_fit`)."""
        cfg = state.cfg
        rest = np.asarray(cfg.patient.rest_posture, float)
        lo, hi = np.asarray(cfg.safety.joint_min, float), np.asarray(cfg.safety.joint_max, float)
        reached = [[float(lo[0]), float(lo[1])], [float(hi[0]), float(hi[1])]]
        fits_q: list[list[np.ndarray]] = [[], []]
        fits_qd: list[list[np.ndarray]] = [[], []]
        fits_tau: list[list[np.ndarray]] = [[], []]
        fits_qdd: list[list[np.ndarray]] = [[], []]
        arm = cfg.arm_model()
        rep = 0
        for j in range(2):
            for side, limit in ((0, lo[j]), (1, hi[j])):
                # the move stops itself at the force threshold; the rig holds the session's own
                # limits (the therapist's), not the threshold: a stop's settling past the
                # threshold plus the rig's margin would vent and latch the rig for the session
                block = self._run(_prom_move(cfg, phase, rest, j, limit), None, limits=cfg.safety)
                if not block.result.trials:
                    raise RigStopped(f"the range-of-motion move of joint {j + 1} did not start: {block.result.events}")
                log = block.result.trials[-1]
                if not self.device.simulated:
                    # the arm stays where the threshold stopped it, against the limb: back to the
                    # rest posture under the session's own limits before the next move
                    self._run(self._hold(cfg, 0.3), None)
                stop = next((e for e in block.result.events if e["event"] == "force_limit_stop"), None)
                end = max(2, _recorded(log))
                q, qd = log.q[:end], log.qd[:end]
                angle = float(q[-1, j])
                reached[side][j] = angle
                force = np.linalg.norm(log.force_meas[:end] - state.offset, axis=1)
                self.record.add_repetition(
                    phase_id,
                    rep,
                    0,
                    _plain(
                        {
                            "joint": j + 1,
                            "direction": "extension" if side == 0 else "flexion",
                            "reached": angle,
                            "stopped_by_force": stop is not None,
                            "peak_force": float(force.max()),
                        }
                    ),
                )
                rep += 1
                tau_ext = _interaction_torque(arm, log, end)
                fits_q[j].append(q[:, j])
                fits_qd[j].append(qd[:, j])
                fits_tau[j].append(tau_ext[:, j])
                fits_qdd[j].append(log.qdd[:end, j])
        stiffness, damping, r2, inertia = _passive_fit((fits_q, fits_qd, fits_tau, fits_qdd), rest)
        state.prom = reached
        state.stiffness = np.asarray(stiffness)
        state.passive = (np.asarray(stiffness), np.asarray(damping), rest)
        state.inertia = np.asarray(inertia)
        out.prom, out.stiffness, out.damping = reached, stiffness, damping
        self._emit("calibration", {"prom": reached, "stiffness": stiffness})
        return {"prom_min": reached[0], "prom_max": reached[1], "stiffness": stiffness, "damping": damping, "r2": r2}

    def _stretch_test(self, phase: StretchTest, state: _SessionState, phase_id: int, out) -> dict:
        from ..analysis.assessment import spasticity_hinge

        if state.prom is None or state.passive is None:
            raise RuntimeError("a stretch test needs the calibration (a prom_check before it)")
        cfg = state.cfg
        lo, hi = np.asarray(state.prom[0]), np.asarray(state.prom[1])
        rest = np.asarray(cfg.patient.rest_posture, float)
        k_fit, b_fit, q0 = state.passive
        inertia = state.inertia if state.inertia is not None else np.zeros(2)
        arm = cfg.arm_model()
        speeds: list[list[np.ndarray]] = [[], []]
        residuals: list[list[np.ndarray]] = [[], []]
        rep = 0
        for j in range(2):
            center, half = 0.5 * (lo[j] + hi[j]), 0.5 * phase.range * (hi[j] - lo[j])
            for a, b in ((center - half, center + half), (center + half, center - half)):
                start, goal = rest.copy(), rest.copy()
                start[j], goal[j] = a, b
                duration = max(1.875 * abs(b - a) / phase.speed, 0.1)
                move = calibration_move(cfg, start.tolist(), goal.tolist(), duration)
                block = self._run(move, None)
                if not block.result.trials:
                    raise RigStopped(f"the stretch of joint {j + 1} did not start: {block.result.events}")
                log = block.result.trials[-1]
                n = _recorded(log)
                tau_limb = _interaction_torque(arm, log, n)
                passive = -k_fit[j] * (log.q[:n, j] - q0[j]) - b_fit[j] * log.qd[:n, j] - inertia[j] * log.qdd[:n, j]
                speeds[j].append(log.qd[:n, j])
                residuals[j].append(tau_limb[:, j] - passive)
                self.record.add_repetition(
                    phase_id,
                    rep,
                    0,
                    _plain({"joint": j + 1, "from": a, "to": b, "peak_speed": float(np.max(np.abs(log.qd[:n, j])))}),
                )
                rep += 1
        gain, threshold, r2 = np.zeros(2), np.full(2, np.nan), np.full(2, np.nan)
        for j in range(2):  # each joint's stretches on their own (the other joint was held)
            v, r = np.concatenate(speeds[j]), np.concatenate(residuals[j])
            fit_j = spasticity_hinge(np.stack([v, v], axis=1), np.stack([r, r], axis=1))
            gain[j], threshold[j], r2[j] = fit_j.gain[j], fit_j.threshold[j], fit_j.r2[j]
        out.spasticity = [float(g) for g in gain]
        out.spasticity_threshold = [float(v) for v in threshold]
        self._emit("stretch", {"spasticity_gain": out.spasticity, "threshold": out.spasticity_threshold})
        return {"spasticity_gain": gain, "spasticity_threshold": threshold, "r2": r2}

    def _exercise(self, phase: Exercise, name: str, state: _SessionState, phase_id, session_id, out) -> dict:
        """An exercise phase (a warm-up, a cool-down: ``phase.kind``): its starting state and
        range (:meth:`_exercise_start`), its repetitions, each assessed and recorded as it ends
        (:meth:`_assess`), its events; an exercise block keeps what it learned and moves its
        range for the next block (:meth:`_next_range`). Returns the phase's summary."""
        if state.prom is None:
            raise RuntimeError("an exercise phase needs the passive range of motion (a prom_check before it)")
        learns = phase.kind == "exercise"
        key = f"paper_sinusoid {phase.frequency:g} Hz"
        learned, start, center, half, fraction = self._exercise_start(phase, state, state.prom, key, learns)
        traj = exercise_trajectory(np.asarray(center).tolist(), np.asarray(half).tolist(), phase.frequency)
        cfg = state.cfg.replace(**{"trajectory": traj, "simulation.iterations": phase.repetitions})
        residuals: list[float] = []
        errors: list[float] = []
        forces: list[float] = []
        assess = self._assessor(cfg, state)

        def on_trial(k, log, it):
            metrics = assess(log, it)
            rid = self.record.add_repetition(phase_id, k - 1, state.block, _plain(metrics), completed=it is not None)
            if metrics.get("rms_impedance_residual") is not None:
                residuals.append(float(np.max(metrics["rms_impedance_residual"])))
            if metrics.get("rms_error") is not None:
                errors.append(float(np.max(metrics["rms_error"])))
            if metrics.get("peak_force") is not None:
                forces.append(float(metrics["peak_force"]))
            self._emit("repetition", {"phase": name, "k": k, "of": phase.repetitions, "id": rid, **_plain(metrics)})

        block = self._run(cfg, learned, on_trial)
        result = block.result
        for e in result.events:
            self.record.add_event(session_id, e["event"], float(e.get("time", 0.0)), _plain(e), phase_id)
        out.events += len(result.events)
        out.repetitions += len(result.iterations)
        state.block += 1
        summary: dict[str, Any] = {
            "range_fraction": fraction,
            "center": center,
            "half_range": half,
            "start": start,
            "repetitions": len(result.iterations),
        }
        if not learns:
            return summary
        out.starts.append(start)
        if residuals:
            if out.first_residual is None:
                out.first_residual = residuals[0]
            out.last_residual = residuals[-1]
        state.learned[key] = (block.theta, block.u_ff, center, half, fraction)
        calibration = {"stiffness": state.stiffness, "range_fraction": fraction, "center": center, "half_range": half}
        self.record.save_learned(self.patient_id, key, session_id, block.theta, block.u_ff, _plain(calibration))
        yielded = any(e["event"] in ("force_limit_yield", "force_limit_stop") for e in result.events)
        state.fraction = self._next_range(fraction, yielded, errors, forces, session_id, phase_id)
        summary["next_range_fraction"] = state.fraction
        summary["first_residual"] = residuals[0] if residuals else None
        summary["last_residual"] = residuals[-1] if residuals else None
        return summary

    def _exercise_start(self, phase: Exercise, state: _SessionState, prom, key: str, learns: bool):
        """What an exercise phase starts from: ``(learned, start, center, half, fraction)``, the
        learned ``(theta, u_ff)`` (None: cold) and why (``start``), and the exercise's center
        and half range (rad, per joint) at its range fraction, within the passive range of
        motion ``prom`` = ``(lo, hi)`` (rad, per joint).

        A warm-up or a cool-down starts from what the exercise blocks learned (this session's,
        or the last session's for a warm-up) on its own, smaller range, as a block whose range
        progressed does; it learns within itself, and what it learns is not kept. An exercise
        block starts from the block before, or from the last session's record when the
        patient's stiffness is within the tolerance and its exercise inside today's range."""
        prog = self.protocol.progression
        lo, hi = np.asarray(prom[0]), np.asarray(prom[1])
        fraction = phase.range
        if learns and state.fraction is not None:
            fraction = float(np.clip(state.fraction, prog.min_range, prog.max_range))
        center, half = 0.5 * (lo + hi), 0.5 * fraction * (hi - lo)
        if key in state.learned:
            # the block before: its learned state, on its own exercise unless the range progressed
            theta, u_ff, c_prev, h_prev, f_prev = state.learned[key]
            if not learns:
                return (theta, u_ff), "warm (this session's exercise, at this phase's range)", center, half, fraction
            if abs(f_prev - fraction) < 1e-12:
                return (theta, u_ff), "warm (this session)", c_prev, h_prev, fraction
            return (theta, u_ff), "warm (this session, the range changed)", center, half, fraction
        stored = self.record.load_learned(self.patient_id, key) if self.protocol.carry.learning else None
        if stored is None:
            return None, "cold", center, half, fraction
        cal = stored.calibration or {}
        before = np.asarray(cal.get("stiffness") or [np.nan, np.nan], float)
        now = state.stiffness
        close = (
            now is not None
            and bool(np.all(np.isfinite(before)))
            and bool(np.all(np.abs(now - before) <= self.protocol.carry.stiffness_tolerance * before))
        )
        c_old = np.asarray(cal.get("center") or [np.nan, np.nan], float)
        h_old = np.asarray(cal.get("half_range") or [np.nan, np.nan], float)
        # the same exercise as last time, if it still lies inside today's range of motion
        inside = bool(np.all(c_old - h_old >= lo - 1e-9) and np.all(c_old + h_old <= hi + 1e-9))
        if not close:
            return None, "cold (the patient's stiffness changed beyond the tolerance)", center, half, fraction
        if not learns:
            learned = (stored.theta, stored.u_ff)
            return learned, "warm (last session's exercise, at this phase's range)", center, half, fraction
        if not inside:
            return None, "cold (last session's exercise lies outside today's range of motion)", center, half, fraction
        fraction = float(cal.get("range_fraction", fraction))
        return (stored.theta, stored.u_ff), "warm (last session)", c_old, h_old, fraction

    def _assessor(self, cfg, state: _SessionState):
        """``assess(log, it) -> metrics`` of one repetition of the exercise ``cfg``: the
        session's per-trial metrics ``it`` (None: not completed) and, from its log (None: not
        kept), the assessment of rehabilitation studies (smoothness, range, the force net of
        the sensor's offset, the limb's torque) and, after a passive fit, the spasticity index."""
        from ..analysis.assessment import assess_repetition, spasticity_index
        from ..trajectories import build_trajectory

        offset = state.offset
        fs = 1.0 / cfg.simulation.dt
        arm = cfg.arm_model()
        q_des = build_trajectory(cfg.trajectory, cfg.simulation.dt).q

        def assess(log, it) -> dict[str, Any]:
            metrics: dict[str, Any] = {key: v for key, v in (it or {}).items() if key != "k"}
            if log is None:
                return metrics
            t = np.arange(len(log.q)) / fs
            force = log.force_meas - offset if log.force_meas is not None else None
            n = _recorded(log)
            tau_limb = _interaction_torque(arm, log, n)  # what the limb exerts on the arm
            metrics.update(
                assess_repetition(
                    t[:n],
                    log.q[:n],
                    log.qd[:n],
                    q_des[:n],
                    force=force[:n] if force is not None else None,
                    tau_patient=tau_limb,
                    fs=fs,
                )
            )
            if state.passive is not None:
                # the resistance left after the passive fit, against speed: velocity-dependent (spastic)
                k_fit, b_fit, q0 = state.passive
                passive = -k_fit * (log.q[:n] - q0) - b_fit * log.qd[:n]
                metrics["spasticity_index"] = [
                    spasticity_index(log.qd[:n, j], tau_limb[:, j], passive[:, j]) for j in range(2)
                ]
            return metrics

        return assess

    def _next_range(self, fraction: float, yielded: bool, errors: list, forces: list, session_id, phase_id) -> float:
        """The next block's range fraction (``[progression]``): backed off after the limb pushed
        the controller to yield or stop, widened after a window of repetitions within the error
        and force bounds, else the same; the change is recorded as an event."""
        prog = self.protocol.progression
        window_err, window_force = errors[-prog.window :], forces[-prog.window :]
        if yielded:
            new = max(prog.min_range, fraction - prog.back_off)
            self.record.add_event(session_id, "back_off", 0.0, {"from": fraction, "to": new}, phase_id)
            return new
        if (
            len(window_err) >= prog.window
            and max(window_err) <= prog.max_rms_error
            and (not window_force or max(window_force) <= prog.max_force)
        ):
            new = min(prog.max_range, fraction + prog.widen)
            self.record.add_event(session_id, "progression", 0.0, {"from": fraction, "to": new}, phase_id)
            return new
        return fraction


def _prom_move(cfg, phase: PromCheck, rest: np.ndarray, j: int, limit: float):
    """The configuration of one range-of-motion move: joint ``j`` from the rest posture
    towards ``limit`` (rad) on a minimum-jerk path at ``phase.speed`` (rad/s, peak), under the
    calibration's position loop (:func:`calibration_move`), stopped (held) where the contact force
    reaches the phase's threshold."""
    goal = rest.copy()
    # stop short of the supervisor's limit: the move, and its overshoot, end inside it
    goal[j] = rest[j] + PROM_REACH * (limit - rest[j])
    duration = max(1.875 * abs(goal[j] - rest[j]) / phase.speed, 0.2)  # a minimum-jerk move's peak speed
    # the calibration's position loop: as stiff as the arm carries, so that the limb's
    # resistance holds the arm back as little as it can
    return calibration_move(
        cfg,
        rest.tolist(),
        goal.tolist(),
        duration,
        **{
            "safety.max_contact_force": phase.force_threshold,
            "safety.yield_fraction": 0.99,
            "safety.force_stop": "hold",
        },
    )


def _passive_fit(fits: tuple, rest: np.ndarray) -> tuple[list, list, list, list]:
    """``(stiffness, damping, r2, inertia)`` per joint (N m/rad, N m s/rad, 1, kg m^2) of the
    limb, fitted to the moves' samples ``fits`` = ``(q, qd, tau, qdd)``, each a list per joint
    of the moves' arrays, with the rest posture ``rest`` (rad) known."""
    from ..analysis.assessment import passive_impedance

    stiffness, damping, r2, inertia = [], [], [], []
    for j in range(2):
        qj, qdj, tj, qddj = (np.concatenate(x[j]) for x in fits)

        def pair(x):
            return np.stack([x, x], axis=1)

        # the limb's inertia fitted too: brisk moves would otherwise bias the stiffness
        fit = passive_impedance(pair(qj), pair(qdj), pair(tj), rest=rest, qdd=pair(qddj))
        stiffness.append(float(fit.stiffness[j]))
        damping.append(float(fit.damping[j]))
        r2.append(float(fit.r2[j]))
        inertia.append(float(fit.inertia[j]) if fit.inertia is not None else 0.0)
    return stiffness, damping, r2, inertia


@dataclass
class _SessionState:
    cfg: Config
    offset: np.ndarray
    fraction: float | None
    prom: list[list[float]] | None = None
    stiffness: np.ndarray | None = None
    passive: tuple | None = None  # the calibration's (stiffness, damping, rest), per joint
    inertia: np.ndarray | None = None  # the limb's inertia about each joint, from the calibration
    block: int = 0
    learned: dict[str, tuple] = field(default_factory=dict)


def _interaction_torque(arm, log, end: int) -> np.ndarray:
    """The torque the limb exerts on the arm (N m, per joint) over the first ``end`` samples:
    the arm's inverse dynamics ``M q'' + C q' + G`` less the torque applied."""
    from ..models.arm import coriolis_matrix_into, gravity_torque_into, mass_matrix_into

    p = arm.params
    out = np.empty((end, 2))
    M, C, G = np.empty((2, 2)), np.empty((2, 2)), np.empty(2)
    for i in range(end):
        q, qd = log.q[i], log.qd[i]
        mass_matrix_into(p, q, M)
        coriolis_matrix_into(p, q, qd, C)
        gravity_torque_into(p, q, G)
        out[i] = M @ log.qdd[i] + C @ qd + G - log.tau[i]
    return out


def _toml(v) -> str:
    import tomli_w

    return tomli_w.dumps({"v": v}).split("=", 1)[1].strip()


def run_course(runner: TherapyRunner, sessions: int) -> list[SessionOutcome]:
    """``sessions`` sessions in a row (a simulated course: the patient changes from day to day).

    Parameters
    ----------
    runner : TherapyRunner
        The runner of the patient's protocol.
    sessions : int
        How many sessions to run.

    Returns
    -------
    list of SessionOutcome
        Each session's outcome, in order.
    """
    return [runner.run_session() for _ in range(sessions)]
