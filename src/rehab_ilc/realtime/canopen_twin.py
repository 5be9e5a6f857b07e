"""The CANopen twin: the simulated arm's joints as two CiA 402 drives, ``canopen`` local nodes on
a python-can bus (``virtual`` in the tests: real library code on both ends of a real bus
abstraction, in one process).

Each drive is a :class:`canopen.LocalNode` with the backend's object dictionary
(:func:`~rehab_ilc.realtime.canopen.drive_dictionary`): its SDO server takes the master's
configuration (heartbeat times, mode of operation, PDO mapping) into the dictionary, its NMT
slave produces its heartbeat, and the twin adds what a drive does beyond that:

* the CiA 402 state machine on the controlword (by SDO or RPDO): fault reset, shutdown, switch
  on, enable operation, quick stop, with the statusword that shows the state;
* cyclic synchronous torque: at each SYNC the target torques received since the last take
  effect on the arm (only with operation enabled: otherwise the torque is off and the arm rests
  on its brakes), the arm is integrated over one period of ``simulation.dt``, and each drive
  sends its TPDOs as its dictionary's mapping says (its RPDOs are decoded by their mapping too);
* the heartbeat consumer: a drive that hears no heartbeat of the controller (0x1016) for its
  consumer time quick-stops.

Fault injection: ``silence(node_id)`` stops a drive's heartbeat (and its TPDOs), as a drive
that lost power or its bus would.
"""

from __future__ import annotations

import functools
import struct
import threading
import time

import numpy as np

from .canopen import CW_FAULT_RESET, TORQUE_UNITS, drive_dictionary

# statuswords (CiA 402)
SW_DISABLED, SW_READY, SW_ON, SW_ENABLED, SW_QUICK_STOP = 0x40, 0x21, 0x23, 0x27, 0x07
_PACK = {8: "<b", 16: "<h", 32: "<l"}
_UPACK = {8: "<B", 16: "<H", 32: "<L"}


class DriveTwin:
    """Two CiA 402 drives on ``channel`` of python-can's ``interface``, driving the simulated arm.

    Parameters
    ----------
    cfg : Config
        The configuration: the arm, its ideal actuator and ``device.canopen``.
    channel : str
        The bus channel (any name on the virtual bus).
    interface : str, optional
        python-can's interface (``virtual``).
    """

    def __init__(self, cfg, channel: str, interface: str = "virtual"):
        import canopen

        from ..simulation.member import Member
        from .device import SimulatedArm

        if cfg.device.canopen is None:
            raise ValueError("device.canopen: the CANopen twin needs the drives' map ([device.canopen])")
        self.cfg, self.co = cfg, cfg.device.canopen
        self.mem = Member(cfg)
        self.arm = SimulatedArm(cfg, self.mem)
        self.arm.x[2:4] = 0.0  # at rest on its brakes
        self.arm.x[6:8] = 0.0
        self.arm.warm_up()
        self.rng = np.random.default_rng(cfg.realtime.seed)
        self.lock = threading.Lock()
        self.network = canopen.Network()
        self.network.connect(interface=interface, channel=channel)
        self.nodes = []
        self.sw = [SW_DISABLED, SW_DISABLED]
        self.target = [0, 0]  # thousandths of the rated torque, received since the last SYNC
        self.applied = np.zeros(4)
        self.silent: set[int] = set()
        self.master_seen: float | None = None
        self.events: list[str] = []
        self.samples = 0
        self.first_sense = True
        for j, node_id in enumerate(self.co.nodes):
            node = canopen.LocalNode(node_id, drive_dictionary())
            self.network.add_node(node)
            node.add_write_callback(lambda j=j, **kw: self._on_write(j, **kw))
            node.add_read_callback(lambda j=j, **kw: self._on_read(j, **kw))
            self.network.subscribe(0x200 + node_id, functools.partial(self._rpdo_frame, j))
            self.nodes.append(node)
        self.network.subscribe(0x80, lambda cob, data, ts: self._sync())
        self.network.subscribe(0x700 + self.co.master, lambda cob, data, ts: self._master_heartbeat())
        self.running = True
        self.monitor = threading.Thread(target=self._watch, name="canopen-heartbeat-consumer", daemon=True)
        self.monitor.start()

    # ------------------------------------------------------------ the drives' objects

    def _on_read(self, j: int, index: int, subindex: int, od):
        if index == 0x6041:
            return self.sw[j]
        if index == 0x6061:
            return int(self._stored(j, 0x6060, 0, 8, signed=True))
        return None

    def _on_write(self, j: int, index: int, subindex: int, od, data: bytes) -> None:
        if index == 0x6040:
            self._controlword(j, struct.unpack("<H", data)[0])

    def _stored(self, j: int, index: int, sub: int, bits: int, signed: bool = False) -> int:
        data = self.nodes[j].get_data(index, sub)
        return struct.unpack((_PACK if signed else _UPACK)[bits], data)[0]

    def _controlword(self, j: int, cw: int) -> None:
        """The CiA 402 state machine's transitions the backend uses."""
        with self.lock:
            sw = self.sw[j]
            if cw & CW_FAULT_RESET:
                sw = SW_DISABLED
            elif cw & 0x02 == 0:  # disable voltage
                sw = SW_DISABLED
            elif cw & 0x04 == 0:  # quick stop
                sw = SW_QUICK_STOP if sw == SW_ENABLED else SW_DISABLED
            elif cw & 0x0F == 0x06:
                sw = SW_READY
            elif cw & 0x0F == 0x07 and sw in (SW_READY, SW_ON, SW_ENABLED):
                sw = SW_ON
            elif cw & 0x0F == 0x0F and sw in (SW_ON, SW_ENABLED, SW_QUICK_STOP):
                if self._stored(j, 0x6060, 0, 8, signed=True) != 10:  # cyclic synchronous torque only
                    sw = SW_ON
                else:
                    sw = SW_ENABLED
            self.sw[j] = sw

    def _rpdo_frame(self, j: int, cob_id: int, data: bytes, timestamp: float) -> None:
        self._rpdo(j, data)

    def _rpdo(self, j: int, data: bytes) -> None:
        """An RPDO1 frame, decoded by the drive's mapping (0x1600)."""
        if self.nodes[j].id in self.silent:
            return
        values = self._unpack(j, 0x1600, data)
        if 0x6071 in values:
            with self.lock:
                self.target[j] = values[0x6071]
        if 0x6040 in values:
            self._controlword(j, values[0x6040])

    def _mapping(self, j: int, index: int) -> list[tuple[int, int, int]]:
        n = self._stored(j, index, 0, 8)
        out = []
        for sub in range(1, n + 1):
            entry = self._stored(j, index, sub, 32)
            out.append((entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF))
        return out

    def _signed(self, j: int, index: int) -> bool:
        """Whether the drive's object ``index`` is a signed integer, as its dictionary says."""
        from canopen.objectdictionary import ODVariable
        from canopen.objectdictionary.datatypes import SIGNED_TYPES

        obj = self.nodes[j].object_dictionary[index]
        return isinstance(obj, ODVariable) and obj.data_type in SIGNED_TYPES

    def _unpack(self, j: int, index: int, data: bytes) -> dict[int, int]:
        values, at = {}, 0
        for obj, _sub, bits in self._mapping(j, index):
            signed = self._signed(j, obj)
            values[obj] = struct.unpack_from((_PACK if signed else _UPACK)[bits], data, at)[0]
            at += bits // 8
        return values

    def _pack(self, j: int, index: int, values: dict[int, int]) -> bytes:
        out = b""
        for obj, _sub, bits in self._mapping(j, index):
            signed = self._signed(j, obj)
            out += struct.pack((_PACK if signed else _UPACK)[bits], values[obj])
        return out

    # ------------------------------------------------------------ the bus's clock

    def _sync(self) -> None:
        """A SYNC: the torques received take effect, one period of the arm, the TPDOs out."""
        co = self.co
        with self.lock:
            enabled = [sw == SW_ENABLED for sw in self.sw]
            tau = np.zeros(4)
            for j in range(2):
                if enabled[j]:
                    tau[j] = self.target[j] / TORQUE_UNITS * co.rated_torque[j]
            vented = not all(enabled)
            self.arm.step(self.samples, np.zeros(4) if vented else tau, (0.0, 0.0), (0.0, 0.0), vented)
            self.arm.sense(self.first_sense, *self._noise())
            self.first_sense = False
            self.samples += 1
            self.applied = tau
            m = self.arm.meas
            frames = []
            for j, node in enumerate(self.nodes):
                if node.id in self.silent or node.nmt.state != "OPERATIONAL":
                    continue
                values = {
                    0x6041: self.sw[j],
                    0x6064: int(round(m[j] * co.counts_per_rad[j])),
                    0x606C: int(round(m[2 + j] * co.velocity_per_rad_s[j])),
                    0x6077: int(round(tau[j] / co.rated_torque[j] * TORQUE_UNITS)),
                }
                for com, mapping in ((0x1800, 0x1A00), (0x1801, 0x1A01)):
                    cob = self._stored(j, com, 1, 32)
                    if cob & 0x80000000:  # not enabled
                        continue
                    frames.append((cob & 0x7FF, self._pack(j, mapping, values)))
        for cob, data in frames:
            self.network.send_message(cob, data)

    def _noise(self):
        nz = self.cfg.noise
        n = self.rng.standard_normal(4) * np.array([nz.position_std] * 2 + [nz.velocity_std] * 2)
        return n[0], n[1], n[2], n[3], 0.0, 0.0

    # ------------------------------------------------------------ heartbeats

    def _master_heartbeat(self) -> None:
        self.master_seen = time.monotonic()

    def _watch(self) -> None:
        """Each drive's heartbeat consumer of the controller (0x1016, as the master set it)."""
        while self.running:
            time.sleep(1e-3)
            now = time.monotonic()
            for j, node in enumerate(self.nodes):
                entry = self._stored(j, 0x1016, 1, 32)
                timeout, producer = (entry & 0xFFFF) / 1000.0, (entry >> 16) & 0x7F
                if not timeout or producer != self.co.master or self.sw[j] != SW_ENABLED:
                    continue
                if self.master_seen is None or now - self.master_seen > timeout:
                    with self.lock:
                        self.sw[j] = SW_QUICK_STOP
                    self.events.append(f"node {node.id}: no heartbeat of the controller for {timeout:g} s: quick stop")

    def silence(self, node_id: int) -> None:
        """Fault injection: the drive ``node_id`` stops its heartbeat and its TPDOs.

        Parameters
        ----------
        node_id : int
            One of ``device.canopen.nodes``.
        """
        self.silent.add(node_id)
        node = next(n for n in self.nodes if n.id == node_id)
        node.nmt.stop_heartbeat()

    def torque_off(self) -> bool:
        """Whether every drive's torque is off (not operation enabled): the arm's safe state.

        Returns
        -------
        bool
            True when no drive applies a torque.
        """
        with self.lock:
            return all(sw != SW_ENABLED for sw in self.sw)

    def close(self) -> None:
        """Stop the drives' heartbeats and leave the bus."""
        self.running = False
        for node in self.nodes:
            try:
                node.nmt.stop_heartbeat()
            except Exception:  # noqa: BLE001 - on the way out
                pass
        try:
            self.network.disconnect()
        except Exception:  # noqa: BLE001 - on the way out
            pass
