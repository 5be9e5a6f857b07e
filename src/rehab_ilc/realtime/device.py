"""The device interface of the real-time loop, and its devices: in-process (also one through
which the controller pauses) and over UDP.

Shaped like ros2_control's hardware interface: each control period the loop calls
``read() -> Measurement``, runs the supervisor and the law, then ``write(Command)``.

Writing a backend for a real arm (e.g. NI-DAQmx, as in the paper: PCI-6289 analog outputs to
the SMC proportional valves, analog inputs from the FESTO pressure sensors and the 3-axis
force sensor, the joint angles from encoders or IMUs) means implementing :class:`Device`:

* ``open()``: create and start the tasks (a hardware-timed analog-input task at the control
  period, an analog-output task for the valves), and leave the valves vented.
* ``read()``: the newest sample: angles (rad) and velocities (rad/s) in the model's joint
  convention (docs/decisions.md), the four muscle-group pressures (bar), the contact
  force in the base frame (N, x and y), the device's time stamp (s) and a sample counter
  ``seq`` that increases by one per sample the hardware clock takes (the DAQ's sample
  index: after a pause of the controller it has moved on by the samples taken meanwhile).
  The supervisor treats a repeated ``seq`` as stale data, and the loop's default late policy
  (``realtime.late_policy = "device"``) keeps the trial's time by it, so a counter that moved
  by reads instead of by samples would keep the reference behind the arm after a pause; a
  read with no new sample since the last (the same ``seq``) makes that cycle send its last
  command again and the trial wait for the next sample.
  ``truth`` stays None: a real arm has no true state to give. ``raw``: where the arm has a
  second, fast channel (a redundant force sensor or encoder read before the anti-aliasing
  filter, as ARMin-style rigs have), its angles, velocities and force unfiltered: the
  supervisor's limits are checked on it as well as on the measurement, so that a filter or
  a quantum the law's measurement goes through cannot hide a limit; None if there is none.
* ``write(command)``: ``Command.mode`` M_PRESSURE with four valve set-points (bar, already
  lead-compensated by the controller) for a muscle arm, M_TORQUE with two joint torques
  (N m) for a torque-controlled one; M_VENT and M_HOLD as below.
* ``safe_state()``: vent every muscle now (all valve set-points 0 bar, or zero torque), from
  any state, also when called twice; it must not raise.
* ``close()``: safe state, then release the hardware.

Nothing in the controller changes with the backend: it sees :class:`Measurement` and sends
:class:`Command`, the same law, supervisor and recording.
"""

from __future__ import annotations

import math
import os
import socket
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from . import packets
from .packets import M_HOLD, M_PRESSURE, M_TORQUE, M_VENT  # noqa: F401  (part of the interface)


class DeviceError(RuntimeError):
    """The device cannot be reached or refused to start."""


@dataclass
class Measurement:
    """One sample of the device's sensors (SI units, bar for pressures)."""

    t: float  # device time stamp (s)
    # the device's sample counter: +1 per sample the device takes on its own clock (for a
    # hardware-timed DAQ its sample index), not per read; late_policy "device" keeps the
    # trial's time by it
    seq: int
    q: np.ndarray  # (2,) rad
    qd: np.ndarray  # (2,) rad/s
    pressure: np.ndarray  # (4,) bar
    force: np.ndarray  # (2,) N, measured contact force
    flags: int = 0  # packets.F_* (vented, watchdog, e-stop)
    truth: np.ndarray | None = (
        None  # simulated devices: x (12), F_true (2), q'' (2), actuator input (4) of the last period
    )
    command_seq: int = -1  # the last command the device applied (-1: not known)
    # s: from sending the command the device echoes (command_seq) to reading this sample, the
    # link's round trip as this controller saw it (at least one control period: the loop reads
    # once per cycle); NaN: not known (a device in process)
    round_trip: float = math.nan
    # the device's fast channel beside the measurement, for the limit checks: angles (2) rad,
    # velocities (2) rad/s and contact force (2) N as the sensors read them before any filter
    # or quantisation the law's measurement goes through (a redundant sensor on a real arm);
    # None: the device has none, and the supervisor checks the measurement alone
    raw: np.ndarray | None = None


@dataclass
class Command:
    mode: int  # M_TORQUE (values[0:2] N m), M_PRESSURE (values bar), M_VENT, M_HOLD
    values: np.ndarray  # (4,)
    trial: int = 0  # 1-based trial the command belongs to (0 outside trials)
    sample: int = 0  # its sample within the trial


class Device(ABC):
    """What the real-time loop needs from an arm.

    Attributes
    ----------
    paced : bool
        False (the default): the loop keeps its own deadlines on the wall clock and ``read``
        returns at once with the newest sample. True: ``read`` blocks until the device's
        clock takes its next sample (a hardware-timed DAQ), and the loop runs on that clock
        instead of its own; samples the device took between two reads are its late cycles.
    """

    paced = False

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def read(self) -> Measurement | None:
        """The newest sample, or None if none has arrived yet (never blocks for long).

        Returns
        -------
        Measurement or None
            The newest sample; None before the first.
        """

    @abstractmethod
    def write(self, command: Command) -> None: ...

    @abstractmethod
    def safe_state(self) -> None:
        """Vent every muscle (zero torque) at once; idempotent; never raises."""

    @abstractmethod
    def close(self) -> None: ...

    def start_trial(self, k: int) -> None:  # noqa: B027 (optional hook: a real device ignores it)
        """Called before trial ``k``'s first sample (a simulated device may reset; a real one ignores it).

        Parameters
        ----------
        k : int
            The trial (1-based).
        """

    def describe(self) -> dict:
        """What the session ran on, for its ``summary.json``.

        Returns
        -------
        dict
            ``backend`` (the device's kind) and whatever else names the hardware (an address,
            a card); the default names the class.
        """
        return {"backend": type(self).__name__}

    def warm_up(self) -> None:  # noqa: B027 (optional hook)
        """Called before the session's first deadline, before ``open``: load whatever the
        device runs per period (a simulated device's compiled pieces), so that no first call
        lands inside a trial. Touches no hardware."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()


class Brakes:
    """The joint brakes of a simulated arm: engaged while it is vented (the arm, and the limb
    strapped to it, stay where they are), released only once commands have been applied for
    ``release`` s, so that muscles fill before they must carry the arm (for an ideal torque
    actuator ``release`` is 0). The pressures follow the valves throughout.

    Parameters
    ----------
    cfg : Config
        The configuration: for muscles ``release`` is ``actuator.dead_time + 3 actuator.lag``,
        rounded up to control periods of ``simulation.dt``.
    """

    def __init__(self, cfg):
        a = cfg.actuator
        self.release_steps = int(math.ceil((a.dead_time + 3.0 * a.lag) / cfg.simulation.dt)) if a.kind == "pam" else 0
        self.park = None
        self.since = 0

    def apply(self, x, qdd, vented: bool) -> None:
        """After a period's integration: hold the arm if the brakes are on.

        Parameters
        ----------
        x : numpy.ndarray
            (12,) the plant's state, in place: while held, the arm's and the limb's angles stay
            where the brakes engaged, their velocities 0.
        qdd : numpy.ndarray
            (2,) the true q'' of the period, set to 0 while held.
        vented : bool
            The arm was vented this period: the brakes engage, and release only ``release`` s
            after it is not.
        """
        if vented:
            self.since = 0
        else:
            self.since += 1
        if vented or self.since <= self.release_steps:
            if self.park is None:
                self.park = x[0:8].copy()
                self.park[2:4] = 0.0
                self.park[6:8] = 0.0
            x[0:8] = self.park
            qdd[:] = 0.0
        else:
            self.park = None


class SimulatedArm:
    """The simulation's plant and sensors as a device has them, one control period at a time:
    the state and the scratch the compiled pieces (:mod:`rehab_ilc.realtime._kernels`) work on,
    the valves' dead-time ring and the :class:`Brakes`. What :class:`SimulatedDevice` and the
    rig server (:mod:`rehab_ilc.realtime.rig`) both run, so they step the same arm.

    Parameters
    ----------
    cfg : Config
        The configuration.
    mem : Member
        The session's :class:`~rehab_ilc.simulation.member.Member`: the plant and sensor
        parameters, the initial state ``x0``, the control period.
    qdd0 : float, optional
        The value of q'' (rad/s^2) before the first period.
    imus : bool, optional
        False: no IMUs even with ``imu.enabled`` (a throwaway arm that loads the compiled
        pieces; the fusion is not compiled).
    """

    def __init__(self, cfg, mem, qdd0: float = 0.0, imus: bool = True):
        from ..core.plant import N_STATE, fresh_trig
        from . import _kernels

        self._kernels = _kernels  # imported once here, not in every period (and not with this module)
        self.cfg, self.mem = cfg, mem
        self.plant = mem.plant  # the trial's (the patient changes from trial to trial)
        self.pam = cfg.actuator.kind == "pam"
        self.x = mem.x0.copy()
        self.xt = self.x.copy()
        self.kbuf = np.zeros((4, N_STATE))
        # the angles' sines and cosines, carried from period to period as the simulation does
        # (a state set from outside matches none of them and is recomputed)
        self.trig = fresh_trig()
        self.force = np.zeros(2)  # true contact force at the last sense or step
        self.f_filt = np.zeros(2)  # the force sensor's low-pass state
        # q_m (2), qd_m (2), f_m (2): the measurement; then the fast channel beside it (not
        # quantised, not filtered: what the limit checks read), q (2), qd (2), F (2)
        self.meas = np.zeros(12)
        self.qdd = np.full(2, qdd0)  # true q'' at the start of the last period
        self.u = np.zeros(4)
        self.delay = np.zeros((mem.plant.dead_steps + 1, 4))
        self.brakes = Brakes(cfg)
        self.imu = None  # the IMUs that measure the angles and rates instead of encoders ([imu])
        if cfg.imu.enabled and imus:
            from ..models.imu import ImuPair

            self.imu = ImuPair(cfg.imu, cfg.arm.lengths, cfg.arm.gravity, mem.dt)
        self.imu_settled = False  # the IMUs rest and fuse at the present posture before their first sample
        self.periods = 0  # control periods stepped: the IMUs sample once per period, however often sensed
        self._imu_period = -1

    def sense(self, first: bool, nq0, nq1, nqd0, nqd1, nf0, nf1) -> None:
        """The sensors at the present state, with this sample's noise, into ``meas``.

        Parameters
        ----------
        first : bool
            Start the force sensor's low-pass at this sample itself.
        nq0, nq1 : float
            The angles' noise (rad).
        nqd0, nqd1 : float
            The velocities' noise (rad/s).
        nf0, nf1 : float
            The force sensor's noise, x and y (N).
        """
        self._kernels.plant_sense(
            self.plant,
            self.mem.sensors,
            self.x,
            self.trig,
            first,
            (nq0, nq1, nqd0, nqd1, nf0, nf1),
            self.force,
            self.f_filt,
            self.meas,
        )
        if self.imu is not None:
            self._sense_imu()

    def _sense_imu(self) -> None:
        """The angles and rates of ``meas`` from the IMUs (the fast channel the limits read stays
        the joints' own). A period's sample is taken once, however often it is sensed."""
        imu, x = self.imu, self.x
        assert imu is not None
        if not self.imu_settled:
            imu.settle(x[0:2])
            self.imu_settled = True
        if self._imu_period != self.periods:
            self._imu_period = self.periods
            qdd = np.nan_to_num(self.qdd)  # before the first period: at rest
            imu.measure(x[0:2], x[2:4], qdd)
        self.meas[0:4] = imu.out

    def step(self, i: int, cmd, td, vol, brakes_on: bool | None) -> None:
        """One period with ``cmd`` held; then the brakes hold the arm if ``brakes_on``.

        Parameters
        ----------
        i : int
            The period's index: the slot of the valves' dead-time ring (muscles).
        cmd : numpy.ndarray
            (4,) the command: valve pressures (bar), through their dead time, or torques (N m,
            the first two).
        td : sequence of float
            (2) the disturbance torque (N m).
        vol : sequence of float
            (2) the patient's voluntary torque (N m).
        brakes_on : bool or None
            The arm is vented (:meth:`Brakes.apply`); None: no brakes, the arm runs free.
        """
        k = self._kernels
        if self.pam:
            k.valves_period(self.plant, i, cmd, self.delay, self.u)
        else:
            self.u[:] = cmd
        k.plant_period(
            self.plant,
            self.mem.dt,
            self.cfg.simulation.substeps,
            (self.x, self.xt, self.kbuf, self.trig),
            self.u,
            (float(td[0]), float(td[1]), float(vol[0]), float(vol[1])),
            self.force,
            self.qdd,
        )
        if brakes_on is not None:
            self.brakes.apply(self.x, self.qdd, brakes_on)
        self.periods += 1

    def warm_up(self) -> None:
        """Load the compiled pieces :meth:`sense` and :meth:`step` run (a first call reads
        numba's cache, milliseconds), on a throwaway arm with this one's types."""
        spare = SimulatedArm(self.cfg, self.mem, imus=False)
        spare.sense(True, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        spare.step(0, np.zeros(4), (0.0, 0.0), (0.0, 0.0), True)
        spare.step(0, np.zeros(4), (0.0, 0.0), (0.0, 0.0), None)

    def truth(self) -> np.ndarray:
        """What a simulated device can tell of its true state.

        Returns
        -------
        numpy.ndarray
            (20,) x (12), F_true (2, N), q'' of the last period (2, rad/s^2), the actuator's
            input over it (4: torques N m, or the muscles' pressure set-points after the valves'
            dead time, bar).
        """
        return np.concatenate([self.x, self.force, self.qdd, self.u])


class SimulatedDevice(Device):
    """The simulation's plant and sensors, in process: each ``write`` advances one control period.

    While vented, and for the first moments after (:class:`Brakes`), the joint brakes hold the
    arm. Between trials (rest) there is no noise. Compiled pieces are the simulation kernel's own.

    Parameters
    ----------
    cfg : Config
        The configuration (a :class:`~rehab_ilc.simulation.member.Member` of it is built).
    reset_each_trial : bool, optional
        Every trial starts from the simulation's initial state with the random inputs that
        :func:`~rehab_ilc.simulation.session.simulate` draws for it (same seed, same order),
        so the loop reproduces ``simulate`` sample for sample. False: the plant runs on from
        trial to trial.
    """

    def __init__(self, cfg, reset_each_trial: bool = True):
        from ..simulation.member import Member

        self.cfg = cfg
        self.mem = Member(cfg)
        self.arm = SimulatedArm(cfg, self.mem, qdd0=np.nan)
        self.reset_each_trial = reset_each_trial
        # the trial's (noise_q, noise_qd, tau_d, noise_f, tau_vol), from start_trial on
        self.inputs: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.i = 0
        self.seq = 0
        self.vented = True
        self.settle = False
        self.command_seq = -1
        self.opened = False

    def open(self) -> None:
        self.opened = True

    def describe(self) -> dict:
        """For the session's ``summary.json``.

        Returns
        -------
        dict
            ``{"backend": "simulated"}``: the configuration's own arm, in this process.
        """
        return {"backend": "simulated"}

    def warm_up(self) -> None:
        self.arm.warm_up()

    def start_trial(self, k: int) -> None:
        arm = self.arm
        arm.plant, nq, nqd, td, nf = self.mem.trial_inputs(k)
        self.inputs = (nq, nqd, td, nf, self.mem.tau_vol)
        self.i = 0
        if self.reset_each_trial:
            arm.x[:] = self.mem.x0
            arm.trig[:] = np.nan  # as a simulated trial starts: from libm's values
            self.settle = True
            arm.brakes.park = None
            arm.brakes.since = arm.brakes.release_steps + 1
            arm.imu_settled = False  # put back at rest at the start posture: the IMUs settle there again

    def _noise(self):
        if self.inputs is None or self.i >= self.mem.n:
            return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        nq, nqd, _, nf, _ = self.inputs
        i = self.i
        return nq[i, 0], nq[i, 1], nqd[i, 0], nqd[i, 1], nf[i, 0], nf[i, 1]

    def read(self) -> Measurement:
        arm = self.arm
        arm.sense(self.i == 0 and self.inputs is not None, *self._noise())
        return Measurement(
            t=self.seq * self.mem.dt,
            seq=self.seq,
            q=arm.meas[0:2].copy(),
            qd=arm.meas[2:4].copy(),
            pressure=arm.x[8:12].copy(),
            force=arm.meas[4:6].copy(),
            flags=packets.F_VENTED if self.vented else 0,
            truth=arm.truth(),
            command_seq=self.command_seq,
            raw=arm.meas[6:12].copy(),
        )

    def write(self, command: Command) -> None:
        arm = self.arm
        if command.mode == M_VENT:
            self.vented = True
        elif command.mode in (M_TORQUE, M_PRESSURE):
            self.vented = False
        cmd = np.zeros(4) if self.vented else np.asarray(command.values, float)
        if arm.pam and self.settle:  # the valves start settled, as the simulation has them
            arm.delay[:] = cmd
            arm.x[8:12] = cmd
        self.settle = False
        inputs = self.inputs if self.i < self.mem.n else None  # the trial's, while it runs
        in_trial = inputs is not None
        td = inputs[2][self.i] if inputs is not None else (0.0, 0.0)
        vol = inputs[4][self.i] if inputs is not None else (0.0, 0.0)
        # a trial reset from the simulation's state runs free, as in the simulation, until a stop
        # vents it: then it rests on its brakes as a vented arm does (and the rig's), rather than
        # fall under its weight with the limb strapped to it
        free = in_trial and self.reset_each_trial and not self.vented
        arm.step(self.i, cmd, td, vol, None if free else self.vented)
        self.i += 1
        self.seq += 1
        self.command_seq += 1

    def safe_state(self) -> None:
        self.vented = True

    def close(self) -> None:
        self.vented = True
        self.opened = False


class PausingDevice(SimulatedDevice):
    """:class:`SimulatedDevice` with a continuous plant (no reset between trials) through which
    the controller pauses, deterministically: before the read of device sample ``s`` in
    ``pauses`` (a mapping ``{s: gap}``), the device runs on for ``gap`` periods with the last
    command held, as an arm does while its controller is away (a pause of the controller's
    machine that the device does not share), and its sample counter moves on by as many.

    What this machine's pauses do to a session over the rig, reproduced without a clock, so
    that what they cost (and what a late-cycle policy or a learning mask buys) can be measured
    run against run. :func:`random_pauses` draws a schedule. ``skipped_in_trial[k]``: the trial
    samples of trial ``k`` the device ran through unseen.

    Parameters
    ----------
    cfg : Config
        The configuration.
    pauses : dict
        ``{s: gap}``: before the read of device sample ``s`` (>= 0) the device runs on for
        ``gap`` (>= 1) periods.

    Raises
    ------
    ValueError
        A sample below 0 or a gap below 1 period.
    """

    def __init__(self, cfg, pauses: dict):
        super().__init__(cfg, reset_each_trial=False)
        for s, gap in pauses.items():
            if int(s) < 0 or int(gap) < 1:
                raise ValueError(f"pauses: device samples >= 0 and gaps >= 1 period, got {s}: {gap}")
        self.pauses = {int(s): int(g) for s, g in pauses.items()}
        self.last_command: Command | None = None
        self.trial = 0
        self.skipped_in_trial: dict[int, int] = {}

    def start_trial(self, k: int) -> None:
        self.trial = k
        super().start_trial(k)

    def write(self, command: Command) -> None:
        self.last_command = command
        super().write(command)

    def read(self) -> Measurement:
        gap = self.pauses.get(self.seq, 0)
        if gap and self.last_command is not None:
            for _ in range(gap):
                if self.inputs is not None and self.i < self.mem.n:
                    self.skipped_in_trial[self.trial] = self.skipped_in_trial.get(self.trial, 0) + 1
                super().write(self.last_command)
        return super().read()


def random_pauses(rate_hz: float, gap_min: int, gap_max: int, seconds: float, dt: float, seed: int = 0) -> dict:
    """A pause schedule for :class:`PausingDevice`: pauses at exponential intervals, each of a
    uniform number of periods.

    Parameters
    ----------
    rate_hz : float
        The pauses' mean rate (Hz, > 0): intervals of mean ``1/rate_hz`` s.
    gap_min : int
        The shortest pause (periods, >= 1).
    gap_max : int
        The longest pause (periods, >= ``gap_min``).
    seconds : float
        The device time the schedule covers (s).
    dt : float
        The control period (s).
    seed : int, optional
        The random generator's seed.

    Returns
    -------
    dict
        ``{s: gap}`` (device sample, pause in periods), as :class:`PausingDevice` takes it.

    Raises
    ------
    ValueError
        ``rate_hz`` not above 0, or not ``1 <= gap_min <= gap_max``.
    """
    if rate_hz <= 0 or not 1 <= gap_min <= gap_max:
        raise ValueError(f"random_pauses: rate_hz > 0 and 1 <= gap_min <= gap_max, got {rate_hz}, {gap_min}, {gap_max}")
    rng = np.random.default_rng(seed)
    out: dict[int, int] = {}
    s, end = 0, int(seconds / dt)
    while True:
        s += 1 + int(rng.exponential(1.0 / (rate_hz * dt)))
        if s >= end:
            return out
        out[s] = int(rng.integers(gap_min, gap_max + 1))


def parse_rig_url(url: str) -> tuple[str, int]:
    """``udp://127.0.0.1:PORT`` -> (host, port); the rig serves loopback only.

    Parameters
    ----------
    url : str
        ``udp://127.0.0.1:PORT`` (or ``udp://localhost:PORT``).

    Returns
    -------
    tuple
        ``("127.0.0.1", PORT)``, the port an int in 1..65534.

    Raises
    ------
    ValueError
        Another scheme, a host other than the loopback, or a port that is not an integer in
        1..65534 (a session uses ``PORT + 1``).
    """
    prefix = "udp://"
    if not url.startswith(prefix):
        raise ValueError(f"--rig: expected udp://127.0.0.1:PORT, got {url!r}")
    return "127.0.0.1", loopback_port(url[len(prefix) :], "the rig serves", 65534, " (a session uses PORT + 1)")


def loopback_port(address: str, who: str, top: int = 65535, why: str = "") -> int:
    """The port of ``HOST:PORT`` whose host must be this machine's loopback.

    Parameters
    ----------
    address : str
        ``127.0.0.1:PORT`` or ``localhost:PORT``.
    who : str
        What serves there, for the refusal of another host ("the rig serves").
    top : int, optional
        The highest port allowed.
    why : str, optional
        Why the range stops at ``top``, for the refusal of a port past it.

    Returns
    -------
    int
        The port, in 1..``top``.

    Raises
    ------
    ValueError
        In one line naming ``--rig``: another host, or a port that is not an integer in range.
    """
    host, _, port = address.rpartition(":")
    if host not in ("127.0.0.1", "localhost"):
        raise ValueError(f"--rig: {who} 127.0.0.1 only, got host {host!r}")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"--rig: port must be an integer in 1..{top}, got {port!r}") from None
    if not 1 <= p <= top:
        raise ValueError(f"--rig: port must be in 1..{top}{why}, got {p}")
    return p


class UdpDevice(Device):
    """The rig server (:mod:`rehab_ilc.realtime.rig`) over UDP on loopback, in an authenticated
    session (:mod:`rehab_ilc.realtime.link`).

    ``open`` proves to the rig that this controller holds its secret (the key file of the rig's
    port, or ``key_file``, or ``$REHAB_ILC_RIG_KEY_FILE``), checks that the rig is configured as
    ``cfg`` is (actuator, patient, control period, the plant's parameters), and opens the
    session; it raises :class:`DeviceError` naming why when it cannot. The session then runs on
    the rig's session port (``PORT + 1``), with this side's socket connected to it: the kernel
    delivers nothing from anyone else. ``read`` takes every datagram that has arrived (the rig's
    alone, one per period: a read after a pause must reach the newest) and returns the newest
    valid sensor packet of the session, with the round trip
    of the command it echoes (``Measurement.round_trip``); packets of another session, with a bad
    tag, malformed, truncated, stale or replayed are counted in ``stats`` and dropped. ``write``
    sends one command packet. ``close`` vents and ends the session, so the rig is free for the
    next controller.

    Parameters
    ----------
    url : str
        The rig, ``udp://127.0.0.1:PORT``.
    cfg : Config
        The session's configuration: its description is compared with the rig's.
    key_file : path-like, optional
        The rig's key file (default: ``$REHAB_ILC_RIG_KEY_FILE``, else the key file of the
        rig's port).
    connect_timeout : float, optional
        How long ``open`` waits for the rig's answer, and then for its first sample (s).
    limits : object, optional
        A ``[safety]`` section (default ``cfg.safety``): the joint, velocity and contact-force
        limits the rig is asked to enforce for the session.

    Raises
    ------
    ValueError
        ``url`` is not a loopback rig URL (:func:`parse_rig_url`).
    KeyFileError
        No ``key_file`` is named and the default key directory cannot be used
        (:func:`~rehab_ilc.realtime.link.runtime_dir`).
    """

    _RING = 4096  # commands whose send time is kept, for the round trip of the one echoed

    def __init__(self, url: str, cfg, key_file=None, connect_timeout: float = 2.0, limits=None):
        from .link import describe, key_path

        self.address = parse_rig_url(url)
        self.url = url
        self.cfg = cfg
        # the limits the rig is asked to hold for the session (a [safety] section): the session's
        # own by default; a move that stops itself at a lower threshold (a range-of-motion
        # check) sends the limits of the session it belongs to instead
        self.limits = cfg.safety if limits is None else limits
        self.description = describe(cfg)
        self.key_path = key_path(self.address[1], key_file)
        self.connect_timeout = connect_timeout
        self.sock: socket.socket | None = None
        self.stats = packets.LinkStats()
        self.session = 0
        self.secret: bytes | None = None
        self.key: packets.MacKey | None = None  # the session's, from the handshake
        self.seq = 0
        self.last: Measurement | None = None
        self.sent = 0
        self.first_seq: int | None = None  # the rig's first sensor packet seen
        self.valid = 0  # valid sensor packets received (also those a newer one superseded)
        self.rig_limits: packets.SessionLimits | None = None  # what the rig enforces for the session (its WELCOME)
        self.rig_accepted = 0  # commands the rig says it accepted, from its newest packet
        self.rig_dropped = 0
        self.session_address = (self.address[0], self.address[1] + 1)  # the rig's session port
        # when each of the last _RING commands went out (perf_counter, s), by seq modulo _RING
        self._sent_seq = [-1] * self._RING
        self._sent_time = [0.0] * self._RING

    def open(self) -> None:
        from .link import KeyFileError, load_key

        try:
            secret = self.secret = load_key(self.key_path)
        except KeyFileError as err:
            raise DeviceError(f"--key-file: {err}") from None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.setblocking(False)
        try:
            serve = f"--preset {self.cfg.preset}" if self.cfg.preset else "CONFIG"
            advice = (
                f"start one with the same arm as this session, e.g. `rehab-ilc rig serve {serve} --port "
                f"{self.address[1]}`, and use that rig's key ({self.key_path})"
            )
            self.session, self.key, self.rig_limits = handshake(
                self.sock,
                self.address,
                secret,
                packets.H_SESSION,
                self.description,
                self.connect_timeout,
                self.stats,
                advice,
                packets.SessionLimits.of(self.limits),
            )
            # the session's traffic: the session port alone (connected: nothing else is delivered)
            self.sock.connect(self.session_address)
            # the first command binds the rig to this session; then wait for its first sample
            deadline = time.monotonic() + self.connect_timeout
            while time.monotonic() < deadline:
                self._send(packets.M_VENT, 0, 0, (0.0, 0.0, 0.0, 0.0))
                time.sleep(0.005)
                if self.read() is not None:
                    return
            raise DeviceError(
                f"the rig at {self.url} opened a session but sent no sensor data within {self.connect_timeout:g} s"
            )
        except BaseException:
            if self.sock is not None:
                self.sock.close()
                self.sock = None
            raise

    def _send(self, mode, trial, sample, values) -> None:
        seq = self.seq
        data = packets.encode_command(self.key, self.session, seq, time.monotonic(), mode, trial, sample, values)
        self.seq += 1
        assert self.sock is not None, "UdpDevice: open() first"
        i = seq % self._RING
        self._sent_seq[i], self._sent_time[i] = seq, time.perf_counter()
        try:
            self.sock.send(data)
            self.sent += 1
        except OSError:  # the rig is gone: the supervisor sees the data go stale
            pass

    def read(self) -> Measurement | None:
        newest = None
        stats, rig, sid, key = self.stats, self.session_address, self.session, self.key
        assert key is not None, "UdpDevice: open() first"  # the handshake made it before the first read
        for data, addr in packets.datagrams(self.sock):
            h, why = packets.header(data)
            if h is None:
                stats.drop(why)
            elif addr != rig:
                stats.drop("from another address")
            elif h.kind != packets.SENSOR:
                stats.drop("unexpected kind")
            elif h.session != sid:
                stats.drop("no such session")
            elif not packets.authentic(data, key, h.length):
                stats.drop("bad tag")
            elif stats.accept(h.seq):
                newest = packets.decode(h, data)[0]
                self.valid += 1
                if self.first_seq is None:
                    self.first_seq = h.seq
        if newest is not None:
            self.rig_accepted, self.rig_dropped = newest.accepted, newest.dropped
            # the round trip of the command the rig echoes; one older than the ring: at least that
            cs = newest.command_seq
            i = cs % self._RING
            if self._sent_seq[i] == cs:
                round_trip = time.perf_counter() - self._sent_time[i]
            elif cs < self.seq - self._RING:
                round_trip = time.perf_counter() - self._sent_time[self.seq % self._RING]
            else:
                round_trip = math.nan
            v = np.array(newest.values)  # one array, the fields are views of it
            self.last = Measurement(
                t=newest.stamp,
                seq=newest.seq,
                q=v[0:2],
                qd=v[2:4],
                pressure=v[4:8],
                force=v[8:10],
                flags=newest.flags,
                truth=None if newest.truth is None else np.array(newest.truth),
                command_seq=newest.command_seq,
                raw=np.array(newest.raw),
                round_trip=round_trip,
            )
        return self.last

    def write(self, command: Command) -> None:
        self._send(command.mode, command.trial, command.sample, command.values.tolist())

    def describe(self) -> dict:
        """The rig's address, for the session's ``summary.json``.

        Returns
        -------
        dict
            ``{"backend": "udp", "url": ...}``.
        """
        return {"backend": "udp", "url": self.url}

    def link_report(self) -> dict:
        """Packets each way: sensor packets the rig numbered vs those that arrived valid, commands
        sent vs those the rig accepted (as of its newest packet; the last few may be in flight),
        and what each side dropped, by reason on this side; the limits the rig enforces for the
        session (rad, rad/s, N).

        Returns
        -------
        dict
            ``sensor_packets``, ``sensor_received``, ``sensor_lost``, ``sensor_dropped`` (by
            reason), ``commands_sent``, ``commands_accepted_by_rig``, ``packets_dropped_by_rig``,
            and ``rig_limits`` (None before a WELCOME).
        """
        numbered = 0 if self.first_seq is None else self.stats.last_seq - self.first_seq + 1
        return {
            "sensor_packets": numbered,
            "sensor_received": self.valid,
            "sensor_lost": numbered - self.valid,
            "sensor_dropped": self.stats.to_dict()["dropped"],
            "commands_sent": self.sent,
            "commands_accepted_by_rig": self.rig_accepted,
            "packets_dropped_by_rig": self.rig_dropped,
            # what the rig vents beyond for this session (the session's limits within its own)
            "rig_limits": None
            if self.rig_limits is None
            else {
                "joint_min": list(self.rig_limits.joint_min),
                "joint_max": list(self.rig_limits.joint_max),
                "max_velocity": self.rig_limits.max_velocity,
                "max_contact_force": self.rig_limits.max_contact_force,
            },
        }

    def safe_state(self) -> None:
        if self.sock is None:
            return
        for _ in range(3):  # UDP may drop one; venting twice is harmless
            self._send(packets.M_VENT, 0, 0, (0.0, 0.0, 0.0, 0.0))

    def close(self) -> None:
        if self.sock is not None:
            self.safe_state()
            # end the session, so the rig is free for the next controller at once (resent until
            # acknowledged, a few times at most: a rig that is gone ends it on its own timeout)
            nonce = os.urandom(packets.NONCE_SIZE)
            data = packets.encode_control(self.key, self.session, self.seq, time.monotonic(), packets.C_BYE, nonce)
            self.seq += 1
            for _ in range(3):
                try:
                    self.sock.send(data)
                except OSError:
                    break
                if _wait_ack(self.sock, self.session_address, self.secret, nonce, time.monotonic() + 0.05) is not None:
                    break
            self.sock.close()
            self.sock = None


def latch_cause(flags: int) -> str:
    """What latched a rig, from its sensor flags, in words.

    Parameters
    ----------
    flags : int
        The rig's sensor flags (``packets.F_*``).

    Returns
    -------
    str
        ``"vented by ..."`` naming the e-stop, the limits and the watchdog that are set, or
        ``"not latched"``.
    """
    causes = [
        what
        for bit, what in (
            (packets.F_ESTOP, "an emergency stop"),
            (packets.F_LIMIT, "one of its limits"),
            (packets.F_WATCHDOG, "its watchdog: commands stopped"),
        )
        if flags & bit
    ]
    return "vented by " + " and ".join(causes) if causes else "not latched"


def handshake(
    sock, address, secret: bytes, purpose: int, description, timeout: float, stats=None, advice=None, limits=None
):
    """HELLO until the rig at ``address`` answers (every 50 ms, for ``timeout`` s).

    Parameters
    ----------
    sock : socket.socket
        A bound, non-blocking UDP socket.
    address : tuple
        The rig's handshake address ``(host, port)``.
    secret : bytes
        The rig's secret, which tags the HELLO and checks the answer.
    purpose : int
        ``packets.H_SESSION`` or ``packets.H_ADMIN``.
    description : Description
        What this side is configured as; for a session, compared with the rig's.
    timeout : float
        How long to keep asking (s).
    stats : LinkStats, optional
        Counts the packets dropped meanwhile (default: a fresh one).
    advice : str, optional
        What the error says to do when no rig answers (default: a hint to serve a rig there).
    limits : SessionLimits, optional
        A session's :class:`~rehab_ilc.realtime.packets.SessionLimits`, which the rig enforces
        too (None: an admin exchange's, unused).

    Returns
    -------
    tuple
        ``(session id, session key as a packets.MacKey, the limits the rig enforces)``.

    Raises
    ------
    DeviceError
        With the rig's reason when it refuses, or when the descriptions differ (checked on this
        side too), or no rig answered.
    """
    from .link import differences, session_key

    limits = packets.NO_LIMITS if limits is None else limits
    nonce = os.urandom(packets.NONCE_SIZE)
    stats = packets.LinkStats() if stats is None else stats
    url = f"udp://{address[0]}:{address[1]}"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            sock.sendto(packets.encode_hello(secret, time.monotonic(), purpose, nonce, description, limits), address)
        except OSError:
            pass
        wait = min(deadline, time.monotonic() + 0.05)
        while time.monotonic() < wait:
            for data, addr in packets.datagrams(sock):
                h, why = packets.header(data)
                if h is None or addr != address or h.kind not in (packets.WELCOME, packets.REFUSE):
                    stats.drop(why or ("from another address" if addr != address else "unexpected kind"))
                    continue
                if not packets.authentic(data, secret, h.length):
                    stats.drop("bad tag")
                    continue
                pkt, why = packets.decode(h, data)
                answer = None if pkt is None else pkt.nonce if h.kind == packets.REFUSE else pkt.client_nonce
                if answer != nonce:
                    stats.drop(why or "not an answer to this hello")
                    continue
                if h.kind == packets.REFUSE:
                    raise DeviceError(f"the rig at {url} refused: {pkt.reason}")
                if purpose == packets.H_SESSION:
                    diff = differences(pkt.description, description)
                    if diff:
                        raise DeviceError(f"the rig at {url} is configured for a different arm: {'; '.join(diff)}")
                return pkt.session, packets.MacKey(session_key(secret, nonce, pkt.rig_nonce, pkt.session)), pkt.limits
            time.sleep(0.002)
    raise DeviceError(
        f"no rig answers at {url}: "
        + (advice or f"is a rig served there (`rehab-ilc rig serve --port {address[1]}`), and is this its key?")
    )


def estop(url: str, timeout: float = 1.0, key_file=None) -> int:
    """Emergency stop of the rig at ``url``, from any local process (no key needed): sends the
    e-stop every 50 ms until the rig acknowledges it, and returns the rig's flags once they say
    vented and latched. The acknowledgement echoes this request's random nonce; where the rig's
    key file is readable its tag is checked too.

    Parameters
    ----------
    url : str
        The rig, ``udp://127.0.0.1:PORT``.
    timeout : float, optional
        How long to keep asking (s).
    key_file : path-like, optional
        The rig's key file (default as :func:`~rehab_ilc.realtime.link.key_path` finds it);
        without a readable one the nonce alone ties the answer to the request.

    Returns
    -------
    int
        The rig's flags (``packets.F_*``), with ``F_ESTOP`` and ``F_VENTED`` set.

    Raises
    ------
    DeviceError
        No rig confirmed within ``timeout`` s.
    ValueError
        ``url`` is not a loopback rig URL (:func:`parse_rig_url`).
    """
    from .link import KeyFileError, key_path, load_key

    address = parse_rig_url(url)
    try:
        secret = load_key(key_path(address[1], key_file))
    except KeyFileError:
        secret = None  # a stop button without the key: the nonce alone ties the answer to the request
    nonce = os.urandom(packets.NONCE_SIZE)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        deadline = time.monotonic() + timeout
        seq = 0
        while time.monotonic() < deadline:
            try:
                s.sendto(packets.encode_control(None, 0, seq, time.monotonic(), packets.C_ESTOP, nonce), address)
            except OSError:
                pass
            seq += 1
            ack = _wait_ack(s, address, secret, nonce, min(deadline, time.monotonic() + 0.05))
            if ack is not None and ack.flags & packets.F_ESTOP and ack.flags & packets.F_VENTED:
                return ack.flags
    raise DeviceError(
        f"no rig confirmed the e-stop at {url} within {timeout:g} s: the arm may still be "
        f"powered; use the rig's own stop"
    )


def admin(url: str, action: int, key_file=None, timeout: float = 2.0) -> int:
    """A reset (``packets.C_RESET``) or shutdown (``C_SHUTDOWN``) of the rig at ``url``, in an
    authenticated exchange (needs the rig's key).

    Parameters
    ----------
    url : str
        The rig, ``udp://127.0.0.1:PORT``.
    action : int
        ``packets.C_RESET`` or ``packets.C_SHUTDOWN``.
    key_file : path-like, optional
        The rig's key file (default as :func:`~rehab_ilc.realtime.link.key_path` finds it).
    timeout : float, optional
        How long the handshake, then the request, may wait for the rig (s, each).

    Returns
    -------
    int
        The flags (``packets.F_*``) of the rig's acknowledgement.

    Raises
    ------
    DeviceError
        The key file cannot be used, or the rig refused or did not answer.
    ValueError
        ``url`` is not a loopback rig URL (:func:`parse_rig_url`).
    """
    from .link import KeyFileError, key_path, load_key

    address = parse_rig_url(url)
    try:
        secret = load_key(key_path(address[1], key_file))
    except KeyFileError as err:
        raise DeviceError(f"--key-file: {err}") from None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        sid, key, _ = handshake(s, address, secret, packets.H_ADMIN, _NO_DESCRIPTION, timeout)
        nonce = os.urandom(packets.NONCE_SIZE)
        deadline = time.monotonic() + timeout
        # one request per exchange: resent unchanged (the rig acts once: its copies are replays)
        data = packets.encode_control(key, sid, 0, time.monotonic(), action, nonce)
        while time.monotonic() < deadline:
            s.sendto(data, address)
            ack = _wait_ack(s, address, secret, nonce, min(deadline, time.monotonic() + 0.05))
            if ack is not None and ack.action == action:
                return ack.flags
    raise DeviceError(f"the rig at {url} did not acknowledge within {timeout:g} s")


_NO_DESCRIPTION = packets.Description(0, 0, 0.0, bytes(8), bytes(8), bytes(8), bytes(8))


def _wait_ack(sock, address, secret, nonce, until):
    while time.monotonic() < until:
        for data, addr in packets.datagrams(sock):
            h, _ = packets.header(data)
            if h is None or addr != address or h.kind != packets.ACK:
                continue
            if secret is not None and not packets.authentic(data, secret, h.length):
                continue
            pkt, _ = packets.decode(h, data)
            if pkt is not None and pkt.nonce == nonce:
                return pkt
        time.sleep(0.002)
    return None
