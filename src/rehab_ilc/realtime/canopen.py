"""The arm behind CiA 402 drives on a CAN bus, through the ``canopen`` package over ``python-can``.

:class:`CanopenDevice` is a :class:`~rehab_ilc.realtime.device.Device` for a motor-driven arm
(``actuator.kind = "ideal"``): one CiA 402 drive a joint, in cyclic synchronous torque mode,
as ``[device.canopen]`` (:class:`~rehab_ilc.io.config.CanopenConfig`) names them.

``open()`` configures each drive over SDO, as a CANopen master does: its heartbeat producer
time (0x1017), its consumer of the controller's heartbeat (0x1016: without one for
``heartbeat_timeout`` s the drive quick-stops), the mode of operation (0x6060 = 10, cyclic
synchronous torque), and the PDO mapping: RPDO1 = controlword (0x6040) and target torque
(0x6071); TPDO1 = statusword (0x6041) and position actual value (0x6064), TPDO2 = velocity
actual value (0x606C) and torque actual value (0x6077), both sent at every SYNC. It starts
the nodes (NMT operational), takes each drive to "switched on" (torque off: the arm on its
brakes) and starts the controller's own heartbeat.

Each period ``read()`` returns the drives' newest TPDOs; ``seq`` counts the SYNCs the drives
answered, so a read with no SYNC since is the same sample. On python-can's virtual bus (the
twin, whose drives step the arm at each SYNC) the device paces the loop (``Device.paced``): a
read waits for the drives' answer to the last SYNC and the session runs on the bus's time; on
a real bus the loop's own deadlines send the SYNC every control period. A drive whose heartbeat has been
silent for ``heartbeat_timeout`` s, or that reports a fault, makes the read raise
:class:`~rehab_ilc.realtime.device.DeviceError` naming the node (the session's protective
stop). ``write()`` sends each drive its torque (enable operation, in thousandths of the rated
torque, refused past what 0x6071 can hold), or a quick stop for a vent or a hold, then the
SYNC at which the drives apply it: the controller's period is the bus's. ``safe_state()``
quick-stops every drive (controlword 0x0002) and never raises.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np

from .device import M_TORQUE, Command, Device, DeviceError, Measurement

CST = 10  # modes of operation: cyclic synchronous torque
# controlwords (CiA 402)
CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE, CW_QUICK_STOP, CW_FAULT_RESET = 0x06, 0x07, 0x0F, 0x02, 0x80
# statusword bits and the states they show (CiA 402, the low bits under mask 0x6F)
SW_FAULT = 0x08
SW_MASK = 0x6F
SW_SWITCHED_ON, SW_OPERATION_ENABLED = 0x23, 0x27
TORQUE_UNITS = 1000.0  # 0x6071 / 0x6077: thousandths of the rated torque
INT16 = 32767


def drive_dictionary():
    """The object dictionary of the CiA 402 drives this backend drives: what its master and its
    twin's local nodes both use (the entries the backend reads, writes and maps).

    Returns
    -------
    canopen.ObjectDictionary
        Communication objects (0x1000, 0x1016, 0x1017, RPDO1, TPDO1-2) and the drive
        profile's (0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6076, 0x6077).
    """
    import canopen
    from canopen.objectdictionary import (
        INTEGER8,
        INTEGER16,
        INTEGER32,
        UNSIGNED8,
        UNSIGNED16,
        UNSIGNED32,
        ODArray,
        ODRecord,
        ODVariable,
    )

    od = canopen.ObjectDictionary()

    def var(name, index, kind, default=0, sub=0):
        v = ODVariable(name, index, sub)
        v.data_type, v.access_type, v.default = kind, "rw", default
        return v

    def record(name, index, subs, cls=ODRecord):
        r = cls(name, index)
        for sub, (sub_name, kind, default) in subs.items():
            r.add_member(var(sub_name, index, kind, default, sub))
        return r

    od.add_object(var("Device type", 0x1000, UNSIGNED32, 0x00020192))
    consumer = {0: ("n", UNSIGNED8, 1), 1: ("t1", UNSIGNED32, 0)}
    od.add_object(record("Consumer heartbeat time", 0x1016, consumer, ODArray))
    od.add_object(var("Producer heartbeat time", 0x1017, UNSIGNED16))
    maps = {s: (f"entry {s}", UNSIGNED32, 0) for s in range(1, 9)}
    for n, (com, mapping) in enumerate(((0x1400, 0x1600),), start=1):
        od.add_object(
            record(
                f"RPDO{n} communication",
                com,
                {0: ("n", UNSIGNED8, 2), 1: ("COB-ID", UNSIGNED32, 0x80000000), 2: ("type", UNSIGNED8, 1)},
            )
        )
        od.add_object(record(f"RPDO{n} mapping", mapping, {0: ("n", UNSIGNED8, 0), **maps}))
    for n, (com, mapping) in enumerate(((0x1800, 0x1A00), (0x1801, 0x1A01)), start=1):
        subs = {
            0: ("n", UNSIGNED8, 5),
            1: ("COB-ID", UNSIGNED32, 0x80000000),
            2: ("type", UNSIGNED8, 1),
            3: ("inhibit", UNSIGNED16, 0),
            5: ("event timer", UNSIGNED16, 0),
        }
        od.add_object(record(f"TPDO{n} communication", com, subs))
        od.add_object(record(f"TPDO{n} mapping", mapping, {0: ("n", UNSIGNED8, 0), **maps}))
    od.add_object(var("Controlword", 0x6040, UNSIGNED16))
    od.add_object(var("Statusword", 0x6041, UNSIGNED16, 0x40))
    od.add_object(var("Modes of operation", 0x6060, INTEGER8))
    od.add_object(var("Modes of operation display", 0x6061, INTEGER8))
    od.add_object(var("Position actual value", 0x6064, INTEGER32))
    od.add_object(var("Velocity actual value", 0x606C, INTEGER32))
    od.add_object(var("Target torque", 0x6071, INTEGER16))
    od.add_object(var("Rated torque", 0x6076, UNSIGNED32, 20000))
    od.add_object(var("Torque actual value", 0x6077, INTEGER16))
    return od


def _canopen():
    try:
        import can  # noqa: F401
        import canopen
    except ImportError as e:  # pragma: no cover - the canopen extra is missing
        raise DeviceError(
            f"the CANopen backend needs canopen and python-can: pip install 'rehab_ilc[canopen]' ({e})"
        ) from e
    return canopen


class CanopenDevice(Device):
    """The arm on two CiA 402 drives, as ``cfg.device.canopen`` names them.

    Parameters
    ----------
    cfg : Config
        The configuration: ``device.canopen``, an ideal (torque) actuator and no patient in the
        cuff (the bus carries no force sensor).
    interface : str
        python-can's interface (``socketcan``, ``pcan``, ``kvaser``, ... ; ``virtual`` for the twin).
    channel : str
        The interface's channel (``can0``; any name on the virtual bus).
    on_close : callable, optional
        Called after ``close()`` released the bus (the twin's stop, when it came with the device).
    """

    def __init__(self, cfg, interface: str, channel: str, on_close=None):
        if cfg.device.canopen is None:
            raise DeviceError("device.canopen: a CANopen device needs the drives' map ([device.canopen])")
        if cfg.actuator.kind != "ideal":
            raise DeviceError("actuator.kind: the CANopen backend drives joint torques (actuator.kind = 'ideal')")
        if cfg.patient.enabled:
            # a force limit and an impedance law on a force that reads zero would act blind
            raise DeviceError(
                "patient.enabled: the CANopen backend measures no contact force (its drives report angles, "
                "rates and torques), so a session with the patient in the cuff, its force limit and a law on "
                "the force cannot run on it; use a backend with a force sensor (daq://, udp://)"
            )
        self.cfg, self.co = cfg, cfg.device.canopen
        self.interface, self.channel, self.on_close = interface, channel, on_close
        self.network: Any = None
        self.nodes: list[Any] = []
        self.heartbeat_task: Any = None
        self.opened = False
        # on the virtual bus the twin's drives step the arm at each SYNC: the bus's time is the
        # SYNC count, and the loop runs on it (a read waits for the drives' answer to the last
        # SYNC); on a real bus the loop's deadlines send a SYNC every period
        self.paced = interface == "virtual"
        self.answered = threading.Condition()
        self.syncs = 0  # SYNCs sent
        self.samples = 0  # SYNCs both drives answered (their TPDO2, the last of each answer)
        self.status = [0, 0]
        self.position = [0, 0]
        self.velocity = [0, 0]
        self.torque = [0, 0]
        self.heard = [0, 0]  # TPDO2s received from each drive
        self.failed: str | None = None  # why a read failed: later reads fail at once
        self.limit = [INT16 / TORQUE_UNITS * r for r in self.co.rated_torque]  # N m 0x6071 holds

    def describe(self) -> dict:
        """The bus and the drives, for the session's ``summary.json``.

        Returns
        -------
        dict
            ``backend`` "canopen", ``interface``, ``channel`` and ``nodes``.
        """
        return {"backend": "canopen", "interface": self.interface, "channel": self.channel, "nodes": self.co.nodes}

    def open(self) -> None:
        """Configure the drives over SDO, start them, switch them on with the torque off, and
        start the controller's heartbeat.

        Raises
        ------
        DeviceError
            The bus cannot be opened, or a drive does not answer or refuses its configuration.
        """
        canopen = _canopen()
        co = self.co
        try:
            self.network = canopen.Network()
            self.network.connect(interface=self.interface, channel=self.channel)
            for j, node_id in enumerate(co.nodes):
                node = self.network.add_node(node_id, drive_dictionary())
                self._configure(node, j)
                self.nodes.append(node)
            self.network.nmt.state = "OPERATIONAL"
            # the controller's heartbeat (state operational, 0x05), which the drives consume
            self.heartbeat_task = self.network.send_periodic(0x700 + co.master, [0x05], co.heartbeat)
            for node in self.nodes:
                for cw in (CW_FAULT_RESET, CW_SHUTDOWN, CW_SWITCH_ON):
                    node.sdo[0x6040].raw = cw
                sw = node.sdo[0x6041].raw
                if sw & SW_MASK != SW_SWITCHED_ON:
                    raise DeviceError(f"CANopen node {node.id}: statusword {sw:#06x} after switch on, not switched on")
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError, OSError) as e:
            self._release()
            raise DeviceError(f"CANopen ({self.interface}/{self.channel}): {e}".splitlines()[0]) from e
        except DeviceError:
            self._release()
            raise
        self.opened = True

    def _configure(self, node, j: int) -> None:
        co = self.co
        node.nmt.state = "PRE-OPERATIONAL"
        node.sdo[0x1017].raw = int(round(co.heartbeat * 1000))
        node.sdo[0x1016][1].raw = (co.master << 16) | int(round(co.heartbeat_timeout * 1000))
        node.sdo[0x6060].raw = CST
        node.sdo[0x6076].raw = int(round(co.rated_torque[j] * 1000))  # mN m
        node.sdo[0x6071].raw = 0
        node.rpdo.read()
        node.tpdo.read()
        rp = node.rpdo[1]
        rp.clear()
        rp.add_variable(0x6040)
        rp.add_variable(0x6071)
        rp.cob_id, rp.trans_type, rp.enabled = 0x200 + node.id, 1, True
        for n, objects in ((1, (0x6041, 0x6064)), (2, (0x606C, 0x6077))):
            tp = node.tpdo[n]
            tp.clear()
            for index in objects:
                tp.add_variable(index)
            tp.cob_id, tp.trans_type, tp.enabled = 0x80 + 0x100 * n + node.id, 1, True
        node.rpdo.save()
        node.tpdo.save()
        node.tpdo[1].add_callback(lambda m, j=j: self._tpdo1(j, m))
        node.tpdo[2].add_callback(lambda m, j=j: self._tpdo2(j, m))

    def _tpdo1(self, j: int, m) -> None:
        self.status[j] = m[0].raw
        self.position[j] = m[1].raw

    def _tpdo2(self, j: int, m) -> None:
        self.velocity[j] = m[0].raw
        self.torque[j] = m[1].raw
        with self.answered:
            self.heard[j] += 1
            self.samples = min(self.heard)
            self.answered.notify_all()

    def read(self) -> Measurement:
        """The drives' newest sample (their TPDOs after the last SYNC), in SI units.

        Returns
        -------
        Measurement
            Angles (rad), rates (rad/s); no pressures or force (zeros); ``seq`` counts the
            SYNCs answered.

        Raises
        ------
        DeviceError
            A drive's heartbeat is silent for ``device.canopen.heartbeat_timeout`` s, or a drive
            reports a fault; every drive is quick-stopped first.
        """
        co = self.co
        if self.failed is not None:  # a drive known lost: no wait for its answer again
            raise DeviceError(self.failed)
        answered = True
        if self.paced:
            with self.answered:
                answered = self.answered.wait_for(lambda: self.samples >= self.syncs, timeout=co.heartbeat_timeout)
        now = time.time()  # python-can stamps the frames it receives on this clock
        for j, node in enumerate(self.nodes):
            seen = node.nmt.timestamp
            if seen is None or now - seen > co.heartbeat_timeout:
                silent = "never heard" if seen is None else f"silent for {now - seen:.3f} s"
                self._fail(
                    f"CANopen drive of joint {j + 1} (node {node.id}): heartbeat {silent} "
                    f"(device.canopen.heartbeat_timeout = {co.heartbeat_timeout:g} s); quick-stopped"
                )
            if self.status[j] & SW_FAULT:
                self._fail(
                    f"CANopen drive of joint {j + 1} (node {node.id}): fault (statusword {self.status[j]:#06x}); "
                    "quick-stopped"
                )
        if not answered:
            self._fail(
                f"CANopen drives: no answer to SYNC {self.syncs} within device.canopen.heartbeat_timeout = "
                f"{co.heartbeat_timeout:g} s; quick-stopped"
            )
        q = np.array([self.position[j] / co.counts_per_rad[j] for j in range(2)])
        qd = np.array([self.velocity[j] / co.velocity_per_rad_s[j] for j in range(2)])
        seq = self.samples
        return Measurement(t=seq * self.cfg.simulation.dt, seq=seq, q=q, qd=qd, pressure=np.zeros(4), force=np.zeros(2))

    def _fail(self, reason: str) -> None:
        self.safe_state()
        self.failed = reason
        raise DeviceError(reason)

    def write(self, command: Command) -> None:
        """Send each drive its torque (or a quick stop), then the SYNC that applies it.

        Parameters
        ----------
        command : Command
            ``M_TORQUE``: the joints' torques (N m) in ``values[0:2]``; a vent or a hold
            quick-stops the drives.

        Raises
        ------
        DeviceError
            A torque past what the drive's target torque can hold (32.767 x its rated torque);
            every drive is quick-stopped first.
        """
        if command.mode == M_TORQUE:
            tau = [float(v) for v in command.values[:2]]
            for j, t in enumerate(tau):
                if not (math.isfinite(t) and abs(t) <= self.limit[j]):
                    self.safe_state()
                    raise DeviceError(
                        f"joint {j + 1}: torque {t:.4g} N m beyond the drive's target torque "
                        f"(+-{self.limit[j]:.4g} N m: device.canopen.rated_torque x 32.767); quick-stopped"
                    )
            for j, node in enumerate(self.nodes):
                self._rpdo(node, CW_ENABLE, int(round(tau[j] / self.co.rated_torque[j] * TORQUE_UNITS)))
        else:
            for node in self.nodes:
                self._rpdo(node, CW_QUICK_STOP, 0)
        self.syncs += 1
        self.network.sync.transmit()

    def _rpdo(self, node, controlword: int, torque: int) -> None:
        rp = node.rpdo[1]
        rp[0].raw, rp[1].raw = controlword, torque
        rp.transmit()

    def safe_state(self) -> None:
        """Quick-stop every drive (controlword 0x0002, target torque 0); never raises (a drive
        that hears nothing from the controller quick-stops on its heartbeat consumer anyway)."""
        for node in self.nodes:
            try:
                self._rpdo(node, CW_QUICK_STOP, 0)
            except Exception:  # noqa: BLE001 - the safe state must not raise
                pass

    def close(self) -> None:
        """Quick-stop the drives, stop the controller's heartbeat, put the nodes in
        pre-operational and release the bus."""
        self.safe_state()
        self._release()

    def _release(self) -> None:
        if self.heartbeat_task is not None:
            try:
                self.heartbeat_task.stop()
            except Exception:  # noqa: BLE001 - on the way out
                pass
            self.heartbeat_task = None
        if self.network is not None:
            try:
                self.network.nmt.state = "PRE-OPERATIONAL"
                self.network.disconnect()
            except Exception:  # noqa: BLE001 - on the way out
                pass
            self.network = None
        self.nodes = []
        self.opened = False
        if self.on_close is not None:
            self.on_close()
