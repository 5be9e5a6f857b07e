"""The arm behind an NI-DAQmx card, through NI's own client library (``nidaqmx``).

:class:`NidaqmxDevice` is a :class:`~rehab_ilc.realtime.device.Device` for the paper's rig:
proportional valves on the card's analog outputs, pressure sensors, a 3-axis force sensor and
the joints' angle and rate sensors on its analog inputs, wired as the configuration's channel
map says (``[device.daq]``, :class:`~rehab_ilc.io.config.DaqConfig`). It talks to the card
through ``nidaqmx`` (``pip install ".[daq]"``): on this machine's driver, or through an NI gRPC
device server (``nidaqmx.GrpcSessionOptions``), NI's or the twin's
(:mod:`rehab_ilc.realtime.daq_twin`).

``open()`` creates its tasks once, outputs first and at their vent value:

1. the valves' analog-output task, hardware-timed single point at the control period;
2. the inputs' analog-input task, hardware-timed single point on the same clock: pressures,
   force axes, angles, rates, each group with its own range;
3. the card's watchdog timer task, with every valve's vent value as its expiration state:
   when the controller stops resetting it for ``device.daq.watchdog`` s (a hang, a crash, a
   stopped process), the card itself vents the valves. It starts with the first read, so that
   the session's set-up between ``open()`` and its first cycle does not trip it (the valves
   hold their vent value until the first command, which follows that read), and is reset a
   quarter of its timeout after the last reset, by this machine's clock.

``read()`` takes the newest sample (it blocks until the card's sample clock has taken one
since the last read: the loop is paced by the card) and the card's own count of samples taken,
which is the measurement's ``seq``: after a pause of the controller it has moved on by the
samples the card took meanwhile. Each value is range-checked on the way in: an input at or
past the rail of its range (a saturated converter, a broken wire) raises
:class:`~rehab_ilc.realtime.device.DeviceError` naming the channel and the quantity, after
venting. ``write()`` converts the valves' set-points (bar) to volts and refuses, venting, a
value outside the valves' range. ``safe_state()`` writes every valve's vent value and never
raises. NI's Python client has no ``DAQmxWaitForNextSampleClock``: the blocking read is what
paces the loop, and lateness shows as the card's sample count moving by more than one.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from .device import M_PRESSURE, M_TORQUE, Command, Device, DeviceError, Measurement

# a reading within this fraction of its range's width from either end is taken as the rail
RAIL = 1e-4
# NI-DAQmx's status for a write to outputs its expired watchdog holds
# (nidaqmx.error_codes.DAQmxErrors.WRITE_FAILED_BECAUSE_WATCHDOG_EXPIRED)
WATCHDOG_EXPIRED = -200678


def _nidaqmx():
    try:
        import nidaqmx
    except ImportError as e:  # pragma: no cover - the daq extra is missing
        raise DeviceError(f"the NI-DAQmx backend needs NI's client library: pip install 'rehab_ilc[daq]' ({e})") from e
    return nidaqmx


class NidaqmxDevice(Device):
    """The arm on an NI-DAQmx card, as the channel map ``cfg.device.daq`` wires it.

    Parameters
    ----------
    cfg : Config
        The configuration: ``device.daq`` (the channel map), ``simulation.dt`` (the card's
        sample clock runs at 1 / dt) and the actuator (muscles: the valves' set-points).
    address : str or None, optional
        ``HOST:PORT`` of an NI gRPC device server (NI's, or the twin of ``rehab-ilc rig serve
        --as daq``); None: the NI-DAQmx driver of this machine.
    name : str, optional
        The prefix of the tasks' names (a task's name is unique on its server).
    read_timeout : float, optional
        How long a read waits for the card's next sample before it fails (s).
    """

    paced = True  # read blocks for the card's next sample: the loop runs on the card's clock

    def __init__(self, cfg, address: str | None = None, name: str = "rehab_ilc", read_timeout: float = 1.0):
        if cfg.device.daq is None:
            raise DeviceError("device.daq: a NI-DAQmx device needs the card's channel map ([device.daq])")
        if cfg.actuator.kind != "pam":
            raise DeviceError("actuator.kind: the NI-DAQmx backend drives the muscles' valves (actuator.kind = 'pam')")
        self.cfg, self.daq = cfg, cfg.device.daq
        self.address, self.name, self.read_timeout = address, name, read_timeout
        self.rate = 1.0 / cfg.simulation.dt
        d = self.daq
        self.groups = [("pressure", d.pressure), ("force", d.force), ("angles", d.angles), ("velocities", d.velocities)]
        self.inputs = [c for _, g in self.groups for c in g.channels]
        self.n_in = len(self.inputs)
        self.buf = np.zeros(self.n_in)
        self.vent = np.full(4, d.valves.vent)
        self.tasks: list = []
        # nidaqmx's tasks, stream reader and writer, and the gRPC channel: set by open
        self.ai: Any = None
        self.ao: Any = None
        self.wd: Any = None
        self.reader: Any = None
        self.writer: Any = None
        self.channel: Any = None
        self.opened = False
        self.product: str | None = None  # the card's product type, as the driver reports it
        # the watchdog is reset a quarter of its timeout after its last reset, on this machine's
        # clock (not every period: one call fewer a period), well inside the timeout
        self.reset_every = self.daq.watchdog / 4
        self.last_reset: float | None = None  # None: the watchdog is not started yet
        self.last_seq: int | None = None  # the card's count at the last read

    # ------------------------------------------------------------ opening

    def _options(self, task: str):
        if self.channel is None:
            return None
        nidaqmx = _nidaqmx()
        return nidaqmx.GrpcSessionOptions(self.channel, task)

    def open(self) -> None:
        """Create and start the tasks (outputs at their vent value first, then the inputs) and
        configure the watchdog (started by the first :meth:`read`); the valves are vented when
        it returns.

        Raises
        ------
        DeviceError
            The card or the server cannot be reached, or refused a channel or the timing.
        """
        nidaqmx = _nidaqmx()
        from nidaqmx.constants import AcquisitionType, WatchdogAOExpirState
        from nidaqmx.stream_readers import AnalogMultiChannelReader
        from nidaqmx.stream_writers import AnalogMultiChannelWriter
        from nidaqmx.system.watchdog import AOExpirationState, WatchdogTask

        d = self.daq
        try:
            if self.address is not None:
                import grpc

                self.channel = grpc.insecure_channel(self.address)
            from nidaqmx.system import Device as DaqDevice

            self.product = DaqDevice(d.device, grpc_options=self._options("")).product_type
            hwtsp = AcquisitionType.HW_TIMED_SINGLE_POINT
            ao = self._task(nidaqmx, "valves")
            for ch in d.valves.channels:
                ao.ao_channels.add_ao_voltage_chan(ch, min_val=d.valves.range[0], max_val=d.valves.range[1])
            ao.timing.cfg_samp_clk_timing(self.rate, sample_mode=hwtsp)
            self.ao = ao
            wd = WatchdogTask(
                d.device, f"{self.name}-watchdog", d.watchdog, grpc_options=self._options(f"{self.name}-watchdog")
            )
            self.tasks.append(wd)
            states = [AOExpirationState(ch, d.valves.vent, WatchdogAOExpirState.VOLTAGE) for ch in d.valves.channels]
            wd.cfg_watchdog_ao_expir_states(states)
            self.wd = wd
            ai = self._task(nidaqmx, "sensors")
            for _, g in self.groups:
                for ch in g.channels:
                    ai.ai_channels.add_ai_voltage_chan(ch, min_val=g.range[0], max_val=g.range[1])
            ai.timing.cfg_samp_clk_timing(self.rate, sample_mode=hwtsp)
            self.ai = ai
            self.writer = AnalogMultiChannelWriter(ao.out_stream, auto_start=False)
            self.writer.verify_array_shape = False  # checked here once: one RPC per write, not two
            self.reader = AnalogMultiChannelReader(ai.in_stream)
            self.reader.verify_array_shape = False
            ao.start()
            self.writer.write_one_sample(self.vent)
            ai.start()
            # the watchdog starts with the first read (below): until the first command after it
            # the valves hold the vent value just written, and the time between open and the
            # loop's first cycle (the session's set-up) is not the loop's to account for
        except nidaqmx.errors.Error as e:
            self._release()
            raise DeviceError(f"NI-DAQmx ({self.address or 'local driver'}): {e}".splitlines()[0]) from e
        self.opened = True

    def describe(self) -> dict:
        """The card and where it was reached, for the session's ``summary.json``.

        Returns
        -------
        dict
            ``backend`` "nidaqmx", ``server`` (the gRPC device server's address, or "local
            driver"), ``device`` (e.g. "Dev1") and ``product`` (e.g. "PCI-6289"; None before
            ``open``).
        """
        return {
            "backend": "nidaqmx",
            "server": self.address or "local driver",
            "device": self.daq.device,
            "product": self.product,
        }

    def _task(self, nidaqmx, role: str):
        name = f"{self.name}-{role}"
        t = nidaqmx.Task(name, grpc_options=self._options(name))
        self.tasks.append(t)
        return t

    # ------------------------------------------------------------ the period

    def read(self) -> Measurement:
        """The newest sample, in SI units (bar for pressures).

        Returns
        -------
        Measurement
            Angles (rad), rates (rad/s), pressures (bar), contact force x and y (N); ``seq``
            is the card's count of samples taken.

        Raises
        ------
        DeviceError
            A read failed (the card stopped, a timeout), or an input sits at the rail of its
            range; the valves are vented first.
        """
        nidaqmx = _nidaqmx()
        try:
            self.reader.read_one_sample(self.buf, timeout=self.read_timeout)
            seq = int(self.ai.in_stream.total_samp_per_chan_acquired)
            now = time.perf_counter()
            if self.last_reset is None:
                self.wd.start()
                self.last_reset = now
            elif now - self.last_reset >= self.reset_every:
                self.wd.reset_timer()
                self.last_reset = now
        except nidaqmx.errors.Error as e:
            self.safe_state()
            raise DeviceError(f"NI-DAQmx read: {e}".splitlines()[0]) from e
        self._check_rails()
        m = self._measurement(seq)
        # the round trip: the last command went out after the last read and took effect at the
        # card's next sample; this sample shows it after the samples taken since (one a period
        # when the loop keeps up), so a loop that keeps falling behind is stopped as a slow link
        if self.last_seq is not None:
            m.round_trip = (seq - self.last_seq) / self.rate
        self.last_seq = seq
        return m

    def _check_rails(self) -> None:
        i = 0
        for key, g in self.groups:
            lo, hi = g.range
            margin = RAIL * (hi - lo)
            for j, ch in enumerate(g.channels):
                v = self.buf[i]
                if not (lo + margin < v < hi - margin):
                    self.safe_state()
                    raise DeviceError(
                        f"device.daq.{key}.channels[{j}] ({ch}) reads {v:.4g} V, at the rail of its range "
                        f"[{lo}, {hi}] V: the quantity may be beyond it (saturated input, broken wire); vented"
                    )
                i += 1

    def _measurement(self, seq: int) -> Measurement:
        d, b = self.daq, self.buf
        p = (b[0:4] - d.pressure.offset) * d.pressure.bar_per_volt
        force = np.asarray(d.force.calibration) @ (b[4:7] - np.asarray(d.force.offset))
        q = (b[7:9] - np.asarray(d.angles.offset)) * np.asarray(d.angles.per_volt)
        qd = (b[9:11] - np.asarray(d.velocities.offset)) * np.asarray(d.velocities.per_volt)
        return Measurement(t=seq / self.rate, seq=seq, q=q, qd=qd, pressure=p, force=force)

    def write(self, command: Command) -> None:
        """Send ``command``: valve set-points (bar) as volts; vent and hold both vent.

        Parameters
        ----------
        command : Command
            The controller's command (``M_PRESSURE``: four set-points, bar).

        Raises
        ------
        DeviceError
            A torque command (the card drives valves), a set-point outside the valves' range,
            or a write the card refused; the valves are vented first.
        """
        if command.mode == M_TORQUE:
            self.safe_state()
            raise DeviceError("the NI-DAQmx backend drives valves: a torque command is refused, vented")
        v = self.daq.valves
        if command.mode == M_PRESSURE:
            volts = v.offset + np.asarray(command.values[:4], dtype=float) / v.bar_per_volt
            bad = [i for i, x in enumerate(volts) if not (v.range[0] <= x <= v.range[1]) or not math.isfinite(x)]
            if bad:
                self.safe_state()
                i = bad[0]
                raise DeviceError(
                    f"valve {i} ({v.channels[i]}): set-point {command.values[i]:.4g} bar is {volts[i]:.4g} V, "
                    f"outside device.daq.valves.range [{v.range[0]}, {v.range[1]}] V; vented"
                )
        else:
            volts = self.vent
        self._write(volts, venting=command.mode != M_PRESSURE)

    def _write(self, volts: np.ndarray, venting: bool) -> None:
        nidaqmx = _nidaqmx()
        try:
            self.writer.write_one_sample(np.ascontiguousarray(volts, dtype=float))
        except nidaqmx.errors.Error as e:
            if venting and getattr(e, "error_code", None) == WATCHDOG_EXPIRED:
                return  # the card's expired watchdog holds the valves at their vent values already
            raise DeviceError(f"NI-DAQmx write: {e}".splitlines()[0]) from e

    def safe_state(self) -> None:
        """Vent every valve (their vent value); never raises (the card's watchdog vents them
        anyway if this cannot reach it)."""
        if self.writer is None:
            return
        try:
            self.writer.write_one_sample(self.vent)
        except Exception:  # noqa: BLE001 - the safe state must not raise; the watchdog backs it
            pass

    def close(self) -> None:
        """Vent, wait for the card's next sample (a hardware-timed output takes effect at the
        sample clock: a task cleared before it would leave the valves at the last set-point),
        then stop and clear the tasks and close the server's channel."""
        self.safe_state()
        if self.reader is not None:
            try:
                self.reader.read_one_sample(self.buf, timeout=self.read_timeout)
            except Exception:  # noqa: BLE001 - on the way out; the watchdog backs the vent
                pass
        self._release()

    def _release(self) -> None:
        for t in reversed(self.tasks):
            try:
                t.close()
            except Exception:  # noqa: BLE001 - releasing what is left, on the way out
                pass
        self.tasks.clear()
        self.ai = self.ao = self.wd = self.reader = self.writer = None
        if self.channel is not None:
            self.channel.close()
            self.channel = None
        self.opened = False
