"""The NI-DAQmx twin: the simulated arm wired to a simulated NI PCI-6289, served over NI's own
gRPC device-server protocol.

``rehab-ilc rig serve --as daq --port P`` runs :class:`DaqTwin`: a ``nidaqmx_grpc.NiDAQmx``
service (the protocol of the NI gRPC Device Server; its stubs ship with ``nidaqmx[grpc]``) on
127.0.0.1 whose one card is ``Dev1``, a PCI-6289, with that card's physical channels
(``Dev1/ai0`` .. ``Dev1/ai31``, ``Dev1/ao0`` .. ``Dev1/ao3``, +-10 V). A program that opens tasks
on it with NI's client library (``nidaqmx.Task(grpc_options=...)``) by the card's own channel
names works, whoever wrote it; :class:`~rehab_ilc.realtime.daq.NidaqmxDevice` is one.

The card is wired to the arm as the configuration's channel map (``[device.daq]``) says: the
valves' analog outputs set the muscles' pressure set-points, and the analog inputs carry the
pressure sensors, the force sensor's three axes and the joints' angle and rate sensors, in
volts through each channel's scaling. Inputs saturate at their task's range and are quantised
to the card's 18 bits over it, as a converter does.

Its sample clock starts with the first hardware-timed task. At each tick the outputs written
since the last tick take effect (hardware-timed single-point output), the arm is integrated
over one period with them held, and the inputs are sampled. A hardware-timed single-point read
returns the newest sample and blocks until there is one newer than the last read (so a loop
that reads is paced by the card's clock); the card counts the samples it took
(``TotalSampPerChanAcquired``), whoever reads them. The clock runs one of two ways:

* ``"stepped"`` (the default of ``rig serve --as daq``): the card takes its next sample when a
  read asks for one. The arm's time is the card's sample count, not the wall clock, so a
  session runs at whatever pace the gRPC calls allow (a few ms a period on a small machine,
  against the 1 ms a period of the presets) and its learning is the simulation's. The
  watchdog keeps the wall clock: a controller that stops calling is vented within its timeout.
* ``"wall"``: ticks at the task's rate on the monotonic clock (absolute deadlines), whoever
  reads, as a real card does; the arm moves on through a pause of the controller. What the
  tests of lateness and of the sample counter use, at rates the gRPC calls can follow.
 Its watchdog timer task, once started, sets every output it was given an
expiration state for to that state when ``timeout`` passes without a reset, and the card then
refuses writes to those outputs until the expiration is cleared: the valves vent even if the
controller's process hangs or dies. While every valve is at its vent value the arm rests on
its brakes (:class:`~rehab_ilc.realtime.device.Brakes`).

The twin simulates the card and the arm, not a supervisor: limits are the controller's and its
safety supervisor's job, the watchdog is the card's. Its patient is the configuration's first
trial's, passive (no voluntary torque, no disturbance): a card has no notion of trials.
"""

from __future__ import annotations

import re
import threading
import time
from concurrent import futures
from dataclasses import dataclass, field

import numpy as np

# NI-DAQmx attribute codes the twin answers (as nidaqmx's own modules and the C API use them)
ATTR_TASK_NAME = 0x1276
ATTR_TASK_CHANNELS = 0x1273
ATTR_TASK_NUM_CHANS = 0x2181
ATTR_TASK_COMPLETE = 0x1274
ATTR_READ_CHANNELS = 0x1823
ATTR_READ_NUM_CHANS = 0x217B
ATTR_READ_TOTAL_SAMPLES = 0x192A
ATTR_WRITE_NUM_CHANS = 0x217E
ATTR_WRITE_TOTAL_SAMPLES = 0x192B
ATTR_CHAN_TYPE = 0x187F
ATTR_AI_MEAS_TYPE = 0x0695
ATTR_AO_OUTPUT_TYPE = 0x1108
ATTR_CHAN_MIN = {0x17DD: "lo", 0x1187: "lo"}  # AI.Min, AO.Min
ATTR_CHAN_MAX = {0x17DE: "hi", 0x1186: "hi"}  # AI.Max, AO.Max
ATTR_WATCHDOG_EXPIRED = 0x21A8
ATTR_WATCHDOG_TIMEOUT = 0x21A9
ATTR_DRIVER_VERSION = (0x1272, 0x1923, 0x2F22)  # major, minor, update
ATTR_DEV_PRODUCT_TYPE = 0x0631
ATTR_SYS_DEV_NAMES = 0x193B
# values
CHAN_AI, CHAN_AO = 10100, 10102
USAGE_VOLTAGE = 10322
SAMPLE_MODE_HWTSP = 12522
WDT_RESET_TIMER, WDT_CLEAR_EXPIRATION = 0, 1
DRIVER_VERSION = (25, 5, 0)
# NI-DAQmx status codes the twin reports (NI's own, nidaqmx.error_codes.DAQmxErrors)
ERR_CHANNEL = -200170  # PHYSICAL_CHAN_DOES_NOT_EXIST
ERR_DEVICE = -200220  # INVALID_DEVICE_ID
ERR_RANGE = -200077  # INVALID_ATTRIBUTE_VALUE
ERR_TIMEOUT = -200284  # SAMPLES_NOT_YET_AVAILABLE
ERR_NO_TASK = -200088  # INVALID_TASK
ERR_EXPIRED = -200678  # WRITE_FAILED_BECAUSE_WATCHDOG_EXPIRED
ERR_NOT_STARTED = -200983  # CANNOT_GET_PROPERTY_WHEN_TASK_NOT_RESERVED_COMMITTED_OR_RUNNING
ERR_DUPLICATE = -200089  # DUPLICATE_TASK
# how the twin's sample clock ticks (Card)
PACINGS = ("stepped", "wall")
MESSAGES = {
    ERR_CHANNEL: "Physical channel specified does not exist on this device.",
    ERR_DEVICE: "Device identifier is invalid.",
    ERR_RANGE: "Requested value is not a supported value for this property.",
    ERR_TIMEOUT: "Some or all of the samples requested have not yet been acquired.",
    ERR_NO_TASK: "Task specified is invalid or does not exist.",
    ERR_EXPIRED: "Watchdog timer expired: outputs are in their expiration states. Clear the expiration.",
    ERR_NOT_STARTED: "Specified operation cannot be performed when the task is not running.",
    ERR_DUPLICATE: "Task cannot be created: a task with this name exists.",
}

PRODUCT = "PCI-6289"
N_AI, N_AO = 32, 4
VOLTS = 10.0
ADC_BITS = 18
_ONE = re.compile(r"^(?P<dev>[A-Za-z][A-Za-z0-9_]*)/(?P<kind>ai|ao)(?P<a>\d+)(?::(?P<b>\d+))?$")


class DaqmxError(Exception):
    """An NI-DAQmx error the twin returns to the client, with the driver's status code.

    Parameters
    ----------
    code : int
        NI-DAQmx's status code (negative: an error).
    detail : str, optional
        What it was about (the channel, the task), after the driver's message.
    """

    def __init__(self, code: int, detail: str = ""):
        super().__init__(f"{MESSAGES.get(code, 'NI-DAQmx error')} {detail}".strip())
        self.code = code


def expand_channels(spec: str, device: str) -> list[str]:
    """The physical channels a DAQmx channel string names, in order.

    Parameters
    ----------
    spec : str
        Channel names as NI-DAQmx takes them: ``Dev1/ai0``, ranges ``Dev1/ai0:3`` and lists
        ``Dev1/ai0, Dev1/ai4``.
    device : str
        The card's name (``Dev1``).

    Returns
    -------
    list of str
        One ``DEVICE/aiN`` or ``DEVICE/aoN`` per channel.

    Raises
    ------
    DaqmxError
        A name that is not a physical channel of the card.
    """
    out = []
    for part in (p.strip() for p in spec.split(",")):
        m = _ONE.match(part)
        if m is None or m["dev"] != device:
            raise DaqmxError(ERR_CHANNEL if m is not None or "/" in part else ERR_DEVICE, f"Channel: {part}")
        top = N_AI if m["kind"] == "ai" else N_AO
        a = int(m["a"])
        b = int(m["b"]) if m["b"] is not None else a
        step = 1 if b >= a else -1
        for n in range(a, b + step, step):
            if n >= top:
                raise DaqmxError(ERR_CHANNEL, f"Channel: {device}/{m['kind']}{n} ({PRODUCT}: {m['kind']}0..{top - 1})")
            out.append(f"{device}/{m['kind']}{n}")
    return out


@dataclass
class _Task:
    """One DAQmx task of the card: its channels with their ranges, timing, state."""

    name: str
    kind: str = ""  # "ai", "ao" or "watchdog"
    channels: list[str] = field(default_factory=list)
    lo: list[float] = field(default_factory=list)
    hi: list[float] = field(default_factory=list)
    rate: float = 0.0
    timed: bool = False  # hardware-timed single point
    started: bool = False
    last_read: int = 0  # the sample index of the last sample read
    written: int = 0
    # watchdog
    timeout: float = -1.0
    expiration: dict[str, float] = field(default_factory=dict)


class Card:
    """The simulated PCI-6289 and the arm wired to it: tasks, sample clock, watchdog, and the
    conversion between volts and the arm's quantities by the channel map.

    Parameters
    ----------
    cfg : Config
        The configuration: the arm (its plant, sensors and noise) and ``device.daq``, the
        wiring of the card's channels.
    clock : callable, optional
        The monotonic clock (s).
    pacing : {"stepped", "wall"}, optional
        How the sample clock ticks: at each timed read (``"stepped"``), or at the task's rate
        on ``clock`` (``"wall"``).
    """

    def __init__(self, cfg, clock=time.monotonic, pacing: str = "stepped"):
        from ..simulation.member import Member
        from .device import SimulatedArm

        if cfg.device.daq is None:
            raise ValueError("device.daq: the DAQ twin needs the card's channel map ([device.daq])")
        if pacing not in PACINGS:
            raise ValueError(f"--clock: one of {', '.join(PACINGS)}, got {pacing!r}")
        self.pacing = pacing
        self.cfg, self.daq = cfg, cfg.device.daq
        self.device = self.daq.device
        self.mem = Member(cfg)
        self.arm = SimulatedArm(cfg, self.mem)
        self.arm.x[2:4] = 0.0  # a rig starts at rest on its brakes
        self.arm.x[6:8] = 0.0
        self.arm.warm_up()
        self.rng = np.random.default_rng(cfg.realtime.seed)
        self.clock = clock
        self.lock = threading.Condition()
        self.tasks: dict[str, _Task] = {}
        self.ao = np.full(N_AO, 0.0)  # volts at the outputs now
        self.ao_next: dict[int, float] = {}  # written, applied at the next sample clock
        self.ai = np.zeros(N_AI)  # the last sample's volts
        self.samples = 0  # samples the clock took
        self.expired = False
        self.wd_reset = 0.0
        self.rate = 0.0
        self.first_sense = True
        self.running = False
        self.thread: threading.Thread | None = None
        self.late = 0  # ticks the twin itself ran late
        wiring = self.daq
        self.valve_ao = [int(c.split("ao")[1]) for c in wiring.valves.channels]
        for c in wiring.valves.channels:
            self.ao[int(c.split("ao")[1])] = wiring.valves.vent
        self.events: list[str] = []
        # fault injection: an input held at these volts whatever its sensor says (a broken wire
        # pulled to a rail, a stuck sensor), by physical channel
        self.stuck: dict[str, float] = {}
        self._wiring()

    # ------------------------------------------------------------ tasks

    def task(self, name: str) -> _Task:
        """The task called ``name``.

        Parameters
        ----------
        name : str
            The task's name.

        Returns
        -------
        _Task
            The task.

        Raises
        ------
        DaqmxError
            No such task (never created, or cleared).
        """
        try:
            return self.tasks[name]
        except KeyError:
            raise DaqmxError(ERR_NO_TASK, f"Task Name: {name}") from None

    def create(self, name: str, kind: str = "") -> _Task:
        """A new task.

        Parameters
        ----------
        name : str
            Its name (empty: one the card makes up).
        kind : str, optional
            ``"watchdog"`` for a watchdog timer task; otherwise set by its first channel.

        Returns
        -------
        _Task
            The task.

        Raises
        ------
        DaqmxError
            A task of that name exists.
        """
        with self.lock:
            if not name:
                name = f"_unnamedTask<{len(self.tasks)}>"
            if name in self.tasks:
                raise DaqmxError(ERR_DUPLICATE, f"Task Name: {name}")
            t = self.tasks[name] = _Task(name, kind)
            return t

    def add_channels(self, t: _Task, kind: str, spec: str, lo: float, hi: float) -> None:
        """Voltage channels added to ``t``.

        Parameters
        ----------
        t : _Task
            The task.
        kind : str
            ``"ai"`` or ``"ao"``.
        spec : str
            The physical channels (:func:`expand_channels`).
        lo, hi : float
            The channels' range (V), within the card's +-10 V.

        Raises
        ------
        DaqmxError
            A channel the card does not have, of the other kind, or a range it cannot take.
        """
        if t.kind not in ("", kind):
            raise DaqmxError(ERR_CHANNEL, f"a task holds one kind of channel: {t.name} has {t.kind}")
        if not (-VOLTS <= lo < hi <= VOLTS):
            raise DaqmxError(ERR_RANGE, f"min {lo} V, max {hi} V: the {PRODUCT} takes -10 V to 10 V")
        names = expand_channels(spec, self.device)
        if any(not n.split("/")[1].startswith(kind) for n in names):
            raise DaqmxError(ERR_CHANNEL, f"{spec}: not {kind} channels")
        t.kind = kind
        t.channels += names
        t.lo += [lo] * len(names)
        t.hi += [hi] * len(names)

    def start(self, t: _Task) -> None:
        """Start ``t``: the sample clock with the first timed task, the watchdog's timer.

        Parameters
        ----------
        t : _Task
            The task.
        """
        with self.lock:
            t.started = True
            if t.kind == "watchdog":
                self.wd_reset = self.clock()
            if t.timed and not self.running:
                self.rate = t.rate
                self.running = True
                # stepped: the reads tick the clock, and a thread keeps the watchdog's wall time
                run = self._run_clock if self.pacing == "wall" else self._run_watchdog
                self.thread = threading.Thread(target=run, name="daq-sample-clock", daemon=True)
                self.thread.start()
            if t.kind == "ai":
                t.last_read = self.samples

    def clear(self, name: str) -> None:
        """Clear the task ``name``; the sample clock stops with the last timed task.

        Parameters
        ----------
        name : str
            The task's name.

        Raises
        ------
        DaqmxError
            No such task.
        """
        with self.lock:
            t = self.tasks.pop(name, None)
            if t is None:
                raise DaqmxError(ERR_NO_TASK, f"Task Name: {name}")
            if not any(x.timed and x.started for x in self.tasks.values()):
                self.running = False
            self.lock.notify_all()

    # ------------------------------------------------------------ reads and writes

    def read(self, t: _Task, timeout: float) -> tuple[np.ndarray, int]:
        """The newest sample of ``t``'s channels, once there is one newer than its last read.

        Parameters
        ----------
        t : _Task
            A started analog-input task.
        timeout : float
            How long to wait for the sample (s; negative: for ever).

        Returns
        -------
        numpy.ndarray
            The channels' volts, saturated at and quantised over each channel's range.
        int
            The sample's index.

        Raises
        ------
        DaqmxError
            The task is not a started input task, or no new sample came within ``timeout``.
        """
        if t.kind != "ai" or not t.started:
            raise DaqmxError(ERR_NOT_STARTED, f"Task Name: {t.name}")
        idx = [int(c.split("ai")[1]) for c in t.channels]
        with self.lock:
            if t.timed and self.pacing == "stepped" and self.running:
                self._tick()  # the read asks for the next sample: the card takes it now
                self.lock.notify_all()
            if t.timed:
                until = self.clock() + (timeout if timeout >= 0 else 1e9)
                while self.samples <= t.last_read and self.running:
                    left = until - self.clock()
                    if left <= 0:
                        raise DaqmxError(ERR_TIMEOUT, f"Task Name: {t.name}")
                    self.lock.wait(left)
                t.last_read = self.samples
            volts = self.ai[idx].copy()
        # the converter: saturated at the channel's range, quantised over it
        lo, hi = np.asarray(t.lo), np.asarray(t.hi)
        q = (hi - lo) / (2**ADC_BITS - 1)
        return np.round((np.clip(volts, lo, hi) - lo) / q) * q + lo, t.last_read

    def write(self, t: _Task, values: np.ndarray) -> None:
        """Volts for ``t``'s outputs: at the next sample clock (timed), at once (on demand).

        Parameters
        ----------
        t : _Task
            An analog-output task.
        values : numpy.ndarray
            One value per channel (V).

        Raises
        ------
        DaqmxError
            Not an output task, a value outside its channel's range, or an output the expired
            watchdog guards.
        """
        if t.kind != "ao" or not t.started and t.timed:
            raise DaqmxError(ERR_NOT_STARTED, f"Task Name: {t.name}")
        if len(values) != len(t.channels):
            raise DaqmxError(ERR_RANGE, f"{len(values)} values for {len(t.channels)} channels")
        for c, v, lo, hi in zip(t.channels, values, t.lo, t.hi, strict=True):
            if not lo <= v <= hi:
                raise DaqmxError(ERR_RANGE, f"Channel: {c}, value {v} V outside [{lo}, {hi}] V")
        with self.lock:
            held = {}
            for c, v in zip(t.channels, values, strict=True):
                n = int(c.split("ao")[1])
                if self.expired and self._guarded(c):
                    raise DaqmxError(ERR_EXPIRED, f"Channel: {c}")
                held[n] = float(v)
            self.ao_next.update(held)
            if not t.timed and not self.running:  # on-demand output with no clock: at once
                for n, v in self.ao_next.items():
                    self.ao[n] = v
                self.ao_next.clear()
            t.written += 1

    def _guarded(self, channel: str) -> bool:
        return any(channel in w.expiration for w in self.tasks.values() if w.kind == "watchdog")

    def watchdog_control(self, t: _Task, action: int) -> None:
        """Reset the watchdog's timer, or clear its expiration (outputs writable again).

        Parameters
        ----------
        t : _Task
            The watchdog timer task.
        action : int
            ``WDT_RESET_TIMER`` or ``WDT_CLEAR_EXPIRATION``.
        """
        with self.lock:
            if action == WDT_RESET_TIMER:
                self.wd_reset = self.clock()
            elif action == WDT_CLEAR_EXPIRATION:
                self.expired = False
                self.wd_reset = self.clock()

    # ------------------------------------------------------------ the sample clock

    def _run_clock(self) -> None:
        period = 1.0 / self.rate
        t_next = self.clock() + period
        while True:
            now = self.clock()
            if now < t_next:
                time.sleep(t_next - now)
            with self.lock:
                if not self.running:
                    self.lock.notify_all()
                    return
                self._tick()
                self.lock.notify_all()
            t_next += period
            now = self.clock()
            if now > t_next + period:  # the twin fell behind: resynchronise rather than burst
                self.late += 1
                t_next = now + period

    def _run_watchdog(self) -> None:
        """The stepped clock's watchdog on the wall clock, every millisecond: a controller that
        stops reading stops the arm's time too, but not the watchdog's."""
        while True:
            time.sleep(1e-3)
            with self.lock:
                if not self.running:
                    self.lock.notify_all()
                    return
                self._watchdog(self.clock())

    def _tick(self) -> None:
        """One sample clock edge (under the lock): the watchdog, the outputs written since the
        last edge, one period of the arm with them held, the inputs sampled."""
        self._watchdog(self.clock())
        for n, v in self.ao_next.items():
            self.ao[n] = v
        self.ao_next.clear()
        v = self.daq.valves
        volts = self.ao[self.valve_ao]
        vented = bool(np.all(np.abs(volts - v.vent) < 1e-9))
        pressures = np.maximum((volts - v.offset) * v.bar_per_volt, 0.0)
        self.arm.step(self.samples, pressures, (0.0, 0.0), (0.0, 0.0), vented)
        self._sense()
        self.samples += 1

    def _watchdog(self, now: float) -> None:
        """Expire the watchdog (under the lock) once ``timeout`` s passed since its last reset:
        every guarded output at its expiration state at once, and writes to them refused."""
        wd = [w for w in self.tasks.values() if w.kind == "watchdog" and w.started and w.timeout > 0]
        if wd and not self.expired and any(now - self.wd_reset > w.timeout for w in wd):
            self.expired = True
            for w in wd:
                for c, v in w.expiration.items():
                    self.ao[int(c.split("ao")[1])] = v
            self.ao_next = {n: v for n, v in self.ao_next.items() if not self._guarded(f"{self.device}/ao{n}")}
            self.events.append(
                f"watchdog expired after {now - self.wd_reset:.3f} s: outputs at their expiration states"
            )

    def _wiring(self) -> None:
        """The channel map as index and scale arrays, once: what each tick's sampling uses."""
        d = self.daq
        idx = lambda channels: np.array([int(c.split("ai")[1]) for c in channels])  # noqa: E731
        self._ai_q, self._ai_qd = idx(d.angles.channels), idx(d.velocities.channels)
        self._ai_p, self._ai_f = idx(d.pressure.channels), idx(d.force.channels)
        self._q_gain, self._q_off = 1.0 / np.asarray(d.angles.per_volt), np.asarray(d.angles.offset)
        self._qd_gain, self._qd_off = 1.0 / np.asarray(d.velocities.per_volt), np.asarray(d.velocities.offset)
        # the force sensor's volts from the force: the least-squares inverse of its calibration (Fz = 0)
        self._f_inv, self._f_off = np.linalg.pinv(np.asarray(d.force.calibration)), np.asarray(d.force.offset)
        nz, c = self.cfg.noise, self.cfg.contact
        self._noise_std = np.array(
            [nz.position_std] * 2 + [nz.velocity_std] * 2 + [c.sensor_std if self.cfg.patient.enabled else 0.0] * 2
        )

    def _sense(self) -> None:
        arm = self.arm
        n = self.rng.standard_normal(6) * self._noise_std if self._noise_std.any() else np.zeros(6)
        arm.sense(self.first_sense, n[0], n[1], n[2], n[3], n[4], n[5])
        self.first_sense = False
        m, d = arm.meas, self.daq
        self.ai[self._ai_q] = m[0:2] * self._q_gain + self._q_off
        self.ai[self._ai_qd] = m[2:4] * self._qd_gain + self._qd_off
        self.ai[self._ai_p] = arm.x[8:12] / d.pressure.bar_per_volt + d.pressure.offset
        self.ai[self._ai_f] = self._f_inv @ m[4:6] + self._f_off
        for ch, v in self.stuck.items():
            self.ai[int(ch.split("ai")[1])] = v


def _service():
    """NI's generated gRPC messages and service base (``nidaqmx[grpc]``), imported on use."""
    try:
        from nidaqmx._stubs import nidaqmx_pb2, nidaqmx_pb2_grpc
    except ImportError as e:  # pragma: no cover - the daq extra is missing
        raise ImportError(
            f"the DAQ twin needs NI's client library with its gRPC extra: pip install 'rehab_ilc[daq]' ({e})"
        ) from e
    return nidaqmx_pb2, nidaqmx_pb2_grpc


# the service's base class is NI's generated one, importable only with the daq extra: made when asked for
# one piece: the service is one class of RPC handlers over one card
def make_servicer(card: Card):
    """The ``nidaqmx_grpc.NiDAQmx`` service of ``card``: the RPCs a program that runs
    hardware-timed single-point analog input and output and a watchdog timer task calls.

    Parameters
    ----------
    card : Card
        The simulated card.

    Returns
    -------
    NiDAQmxServicer
        The servicer, for ``nidaqmx_pb2_grpc.add_NiDAQmxServicer_to_server``. An RPC it does
        not serve answers ``UNIMPLEMENTED``, which NI's client reports as an operation the
        device server does not support.
    """
    import grpc
    import session_pb2

    pb, pbg = _service()

    def rpc(fn):
        """An RPC whose DaqmxError becomes the driver's error, as NI's server reports it: the
        status code in the ``ni-error`` trailing metadata.

        Parameters
        ----------
        fn : callable
            ``fn(self, request)``, the handler.

        Returns
        -------
        callable
            The gRPC method ``(self, request, context)``.
        """

        def call(self, request, context):
            try:
                return fn(self, request)
            except DaqmxError as e:
                context.set_trailing_metadata((("ni-error", str(e.code)),))
                context.abort(grpc.StatusCode.UNKNOWN, str(e))

        return call

    def session(name):
        return session_pb2.Session(name=name)

    def ok(kind, **kw):
        return getattr(pb, kind + "Response")(status=0, **kw)

    def chans(t: _Task) -> str:
        return ",".join(t.channels)

    class Servicer(pbg.NiDAQmxServicer):  # type: ignore[name-defined,misc]
        @rpc
        def GetSystemInfoAttributeUInt32(self, r):
            if r.attribute_raw in ATTR_DRIVER_VERSION:
                return ok(
                    "GetSystemInfoAttributeUInt32", value=DRIVER_VERSION[ATTR_DRIVER_VERSION.index(r.attribute_raw)]
                )
            raise DaqmxError(ERR_RANGE, f"system attribute {r.attribute_raw:#x}")

        @rpc
        def GetSystemInfoAttributeString(self, r):
            if r.attribute_raw == ATTR_SYS_DEV_NAMES:
                return ok("GetSystemInfoAttributeString", value=card.device)
            raise DaqmxError(ERR_RANGE, f"system attribute {r.attribute_raw:#x}")

        @rpc
        def GetDeviceAttributeString(self, r):
            if r.device_name != card.device:
                raise DaqmxError(ERR_DEVICE, f"Device: {r.device_name}")
            if r.attribute_raw == ATTR_DEV_PRODUCT_TYPE:
                return ok("GetDeviceAttributeString", value=PRODUCT)
            raise DaqmxError(ERR_RANGE, f"device attribute {r.attribute_raw:#x}")

        @rpc
        def CreateTask(self, r):
            t = card.create(r.session_name)
            return ok("CreateTask", task=session(t.name), new_session_initialized=True)

        @rpc
        def CreateWatchdogTimerTaskEx(self, r):
            if r.device_name != card.device:
                raise DaqmxError(ERR_DEVICE, f"Device: {r.device_name}")
            t = card.create(r.session_name, "watchdog")
            t.timeout = float(r.timeout)
            return ok("CreateWatchdogTimerTaskEx", task=session(t.name), new_session_initialized=True)

        @rpc
        def CreateAIVoltageChan(self, r):
            card.add_channels(card.task(r.task.name), "ai", r.physical_channel, r.min_val, r.max_val)
            return ok("CreateAIVoltageChan")

        @rpc
        def CreateAOVoltageChan(self, r):
            card.add_channels(card.task(r.task.name), "ao", r.physical_channel, r.min_val, r.max_val)
            return ok("CreateAOVoltageChan")

        @rpc
        def CfgSampClkTiming(self, r):
            t = card.task(r.task.name)
            if r.sample_mode_raw != SAMPLE_MODE_HWTSP:
                raise DaqmxError(ERR_RANGE, "the twin's tasks are hardware-timed single point (sample_mode)")
            if not 1.0 <= r.rate <= 10_000.0:
                raise DaqmxError(ERR_RANGE, f"rate {r.rate} Hz: the twin's clock runs at 1 Hz to 10 kHz")
            if card.running and abs(r.rate - card.rate) > 1e-9:
                raise DaqmxError(ERR_RANGE, f"rate {r.rate} Hz: the card's sample clock runs at {card.rate} Hz")
            t.rate, t.timed = float(r.rate), True
            return ok("CfgSampClkTiming")

        @rpc
        def CfgWatchdogAOExpirStates(self, r):
            t = card.task(r.task.name)
            names = expand_channels(r.channel_names, card.device)
            for n, v in zip(names, r.expir_state_array, strict=True):
                if not n.split("/")[1].startswith("ao") or not -VOLTS <= v <= VOLTS:
                    raise DaqmxError(ERR_RANGE, f"expiration state {v} V for {n}")
                t.expiration[n] = float(v)
            return ok("CfgWatchdogAOExpirStates")

        @rpc
        def ControlWatchdogTask(self, r):
            card.watchdog_control(card.task(r.task.name), r.action_raw)
            return ok("ControlWatchdogTask")

        @rpc
        def GetWatchdogAttributeBool(self, r):
            card.task(r.task.name)
            if r.attribute_raw == ATTR_WATCHDOG_EXPIRED:
                return ok("GetWatchdogAttributeBool", value=card.expired)
            raise DaqmxError(ERR_RANGE, f"watchdog attribute {r.attribute_raw:#x}")

        @rpc
        def GetWatchdogAttributeDouble(self, r):
            t = card.task(r.task.name)
            if r.attribute_raw == ATTR_WATCHDOG_TIMEOUT:
                return ok("GetWatchdogAttributeDouble", value=t.timeout)
            raise DaqmxError(ERR_RANGE, f"watchdog attribute {r.attribute_raw:#x}")

        @rpc
        def StartTask(self, r):
            card.start(card.task(r.task.name))
            return ok("StartTask")

        @rpc
        def StopTask(self, r):
            card.task(r.task.name).started = False
            return ok("StopTask")

        @rpc
        def TaskControl(self, r):
            card.task(r.task.name)
            return ok("TaskControl")

        @rpc
        def ClearTask(self, r):
            card.clear(r.task.name)
            return ok("ClearTask")

        @rpc
        def GetTaskAttributeString(self, r):
            t = card.task(r.task.name)
            if r.attribute_raw == ATTR_TASK_NAME:
                return ok("GetTaskAttributeString", value=t.name)
            if r.attribute_raw == ATTR_TASK_CHANNELS:
                return ok("GetTaskAttributeString", value=chans(t))
            raise DaqmxError(ERR_RANGE, f"task attribute {r.attribute_raw:#x}")

        @rpc
        def GetTaskAttributeUInt32(self, r):
            t = card.task(r.task.name)
            if r.attribute_raw == ATTR_TASK_NUM_CHANS:
                return ok("GetTaskAttributeUInt32", value=len(t.channels))
            raise DaqmxError(ERR_RANGE, f"task attribute {r.attribute_raw:#x}")

        @rpc
        def GetTaskAttributeBool(self, r):
            t = card.task(r.task.name)
            if r.attribute_raw == ATTR_TASK_COMPLETE:
                return ok("GetTaskAttributeBool", value=not t.started)
            raise DaqmxError(ERR_RANGE, f"task attribute {r.attribute_raw:#x}")

        @rpc
        def GetReadAttributeString(self, r):
            t = card.task(r.task.name)
            if r.attribute_raw == ATTR_READ_CHANNELS:
                return ok("GetReadAttributeString", value=chans(t))
            raise DaqmxError(ERR_RANGE, f"read attribute {r.attribute_raw:#x}")

        @rpc
        def GetReadAttributeUInt32(self, r):
            t = card.task(r.task.name)
            if r.attribute_raw == ATTR_READ_NUM_CHANS:
                return ok("GetReadAttributeUInt32", value=len(t.channels))
            raise DaqmxError(ERR_RANGE, f"read attribute {r.attribute_raw:#x}")

        @rpc
        def GetReadAttributeUInt64(self, r):
            card.task(r.task.name)
            if r.attribute_raw == ATTR_READ_TOTAL_SAMPLES:
                return ok("GetReadAttributeUInt64", value=card.samples)
            raise DaqmxError(ERR_RANGE, f"read attribute {r.attribute_raw:#x}")

        @rpc
        def GetWriteAttributeUInt32(self, r):
            t = card.task(r.task.name)
            if r.attribute_raw == ATTR_WRITE_NUM_CHANS:
                return ok("GetWriteAttributeUInt32", value=len(t.channels))
            raise DaqmxError(ERR_RANGE, f"write attribute {r.attribute_raw:#x}")

        @rpc
        def GetWriteAttributeUInt64(self, r):
            t = card.task(r.task.name)
            if r.attribute_raw == ATTR_WRITE_TOTAL_SAMPLES:
                return ok("GetWriteAttributeUInt64", value=t.written)
            raise DaqmxError(ERR_RANGE, f"write attribute {r.attribute_raw:#x}")

        @rpc
        def GetChanAttributeInt32(self, r):
            t = card.task(r.task.name)
            if r.attribute_raw == ATTR_CHAN_TYPE:
                return ok("GetChanAttributeInt32", value_raw=CHAN_AI if t.kind == "ai" else CHAN_AO)
            if r.attribute_raw in (ATTR_AI_MEAS_TYPE, ATTR_AO_OUTPUT_TYPE):
                return ok("GetChanAttributeInt32", value_raw=USAGE_VOLTAGE)
            raise DaqmxError(ERR_RANGE, f"channel attribute {r.attribute_raw:#x}")

        @rpc
        def GetChanAttributeDouble(self, r):
            t = card.task(r.task.name)
            names = expand_channels(r.channel, card.device) if r.channel else t.channels
            i = t.channels.index(names[0]) if names[0] in t.channels else 0
            if r.attribute_raw in ATTR_CHAN_MIN:
                return ok("GetChanAttributeDouble", value=t.lo[i])
            if r.attribute_raw in ATTR_CHAN_MAX:
                return ok("GetChanAttributeDouble", value=t.hi[i])
            raise DaqmxError(ERR_RANGE, f"channel attribute {r.attribute_raw:#x}")

        @rpc
        def ReadAnalogF64(self, r):
            t = card.task(r.task.name)
            if r.num_samps_per_chan not in (1, -1):
                raise DaqmxError(ERR_RANGE, "a hardware-timed single-point read takes one sample per channel")
            volts, _ = card.read(t, r.timeout)
            if r.array_size_in_samps < len(volts):
                raise DaqmxError(ERR_RANGE, f"array of {r.array_size_in_samps} for {len(volts)} channels")
            return ok("ReadAnalogF64", read_array=list(volts), samps_per_chan_read=1)

        @rpc
        def ReadAnalogScalarF64(self, r):
            t = card.task(r.task.name)
            volts, _ = card.read(t, r.timeout)
            return ok("ReadAnalogScalarF64", value=float(volts[0]))

        @rpc
        def WriteAnalogF64(self, r):
            t = card.task(r.task.name)
            card.write(t, np.asarray(r.write_array, dtype=float))
            return ok("WriteAnalogF64", samps_per_chan_written=1)

        @rpc
        def WriteAnalogScalarF64(self, r):
            card.write(card.task(r.task.name), np.array([r.value]))
            return ok("WriteAnalogScalarF64")

        @rpc
        def GetErrorString(self, r):
            return ok("GetErrorString", error_string=MESSAGES.get(r.error_code, f"NI-DAQmx status {r.error_code}"))

        @rpc
        def GetExtendedErrorInfo(self, r):
            return ok("GetExtendedErrorInfo", error_string="")

    return Servicer()


class DaqTwin:
    """The twin's gRPC server on 127.0.0.1: :class:`Card` behind :func:`make_servicer`.

    Parameters
    ----------
    cfg : Config
        The configuration, with its ``[device.daq]`` channel map.
    port : int
        The TCP port (0: any free one; the one bound is :attr:`port`).
    host : str, optional
        ``127.0.0.1`` (the twin serves this machine only).
    log : callable, optional
        Where events are printed.
    pacing : {"stepped", "wall"}, optional
        How the card's sample clock ticks (:class:`Card`).
    """

    def __init__(self, cfg, port: int, host: str = "127.0.0.1", log=print, pacing: str = "stepped"):
        import grpc

        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"--host: the DAQ twin serves 127.0.0.1 only, got {host!r}")
        if not 0 <= port <= 65535:
            raise ValueError(f"--port: must be in 0..65535, got {port}")
        _, pbg = _service()
        self.card = Card(cfg, pacing=pacing)
        self.log = log
        # one worker per call in flight: a read blocks until the next sample clock
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
        pbg.add_NiDAQmxServicer_to_server(make_servicer(self.card), self.server)
        self.port = self.server.add_insecure_port(f"127.0.0.1:{port}")
        if self.port == 0:
            raise OSError(f"--port {port}: cannot listen on 127.0.0.1:{port}")

    def serve(self, duration: float | None = None, stop=None) -> None:
        """Serve until ``duration`` s have passed or ``stop()`` is true, printing the card's
        events (the watchdog's expiry) as they happen; then stop.

        Parameters
        ----------
        duration : float or None, optional
            How long to serve (s; None: until ``stop``).
        stop : callable, optional
            Asked every 50 ms; True ends the serving (a Ctrl-C, a SIGTERM).
        """
        self.server.start()
        self.log(
            f"DAQ twin: {self.card.device} ({PRODUCT}), sample clock {self.card.pacing}, on grpc 127.0.0.1:{self.port}"
        )
        seen = 0
        end = None if duration is None else time.monotonic() + duration
        try:
            while (end is None or time.monotonic() < end) and not (stop is not None and stop()):
                time.sleep(0.05)
                while seen < len(self.card.events):
                    self.log(f"DAQ twin: {self.card.events[seen]}")
                    seen += 1
        finally:
            self.close()

    def close(self) -> None:
        """Stop serving; the sample clock stops."""
        with self.card.lock:
            self.card.running = False
            self.card.lock.notify_all()
        self.server.stop(0)
