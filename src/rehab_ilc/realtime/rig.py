"""The simulated rig: the plant of the simulation in real time, behind UDP on 127.0.0.1.

``rehab-ilc rig serve [CONFIG] --port P`` runs :class:`RigServer`. Every control period
(absolute deadlines on the monotonic clock) it

1. drains the socket: command packets (the newest valid one is applied; malformed,
   truncated, replayed and out-of-order ones are counted and dropped) and control packets
   (e-stop, reset, shutdown);
2. runs its watchdog: once commands have started, none for ``realtime.watchdog`` s (20 ms by
   default) vents every muscle (zero torque for an ideal actuator) and latches ``F_WATCHDOG``;
   an e-stop does the same with ``F_ESTOP``. Latched, it ignores commands until a reset
   (``rehab-ilc rig reset``), after which it waits vented for new commands;
3. integrates the plant (arm, patient, muscles with the valves' lag and dead time) over the
   period with the command held, with the compiled pieces of the simulation kernel;
4. measures (the simulation's sensor model, its own seeded noise) and sends one sensor packet
   to the controller that last commanded it, with its flags, the sequence number of the
   command it applied and its link counters, and its true state (a simulated rig can).

Commands carry the trial and sample they belong to: the rig uses them for what the
simulated patient does at that point of the exercise (voluntary torque, stiffness of that
trial). While vented (before the first command, after a watchdog or e-stop) the joint brakes
hold the arm where it is, as a vented rehabilitation arm rests on its brakes or stops, and
release only once the muscles have had time to fill (:class:`~rehab_ilc.realtime.device.Brakes`);
the pressures still follow the valves. Events (watchdog, e-stop, reset) are printed and kept in
``events``.
"""

from __future__ import annotations

import socket
import time

import numpy as np

from . import packets as P
from .clock import wait_until


class RigServer:
    def __init__(self, cfg, port: int, host: str = "127.0.0.1", log=print):
        from ..simulation.session import Member, patient_params, _tup
        from .device import SimulatedArm

        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"--host: the rig serves 127.0.0.1 only, got {host!r}")
        if not 0 <= port <= 65535:
            raise ValueError(f"--port: must be in 0..65535, got {port}")
        self.cfg = cfg
        self.mem = Member(cfg)
        self.dt = cfg.simulation.dt
        self._patient_of = lambda k: self.mem.plant._replace(
            patient=_tup(patient_params(cfg, self.mem.factors[min(max(k, 1), len(self.mem.factors)) - 1])))
        # the arm as SimulatedDevice steps it; its brakes hold it while vented and until the
        # muscles have filled
        self.arm = SimulatedArm(cfg, self.mem)
        self.cmd = np.zeros(4)
        self.rng = np.random.default_rng(cfg.realtime.seed)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.commands = P.LinkStats()
        self.controls = P.LinkStats()
        self.peer = None
        self.seq = 0
        self.tick = 0
        self.state_flags = P.F_VENTED
        self.active = False        # commands have started (the watchdog is armed)
        self.last_command_time = None
        self.last_command_tick = None
        self.command_seen_tick = False
        self.command_seq = 0
        self.mode = P.M_VENT
        self.trial, self.sample = 0, 0
        self.current_trial = None
        self.events: list[dict] = []
        self.log = log
        self.running = False
        self.first_sense = True
        # load the compiled pieces before the first tick (a first call reads numba's cache), on
        # a throwaway arm with the live one's types
        spare = SimulatedArm(cfg, self.mem)
        spare.sense(True, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        spare.step(0, np.zeros(4), (0.0, 0.0), (0.0, 0.0), True)
        P.decode(P.encode_command(0, 0.0, P.M_VENT, 0, 0, (0.0,) * 4))

    def _event(self, event: str, detail: str) -> None:
        e = {"tick": self.tick, "time": self.tick * self.dt, "event": event, "detail": detail}
        self.events.append(e)
        if self.log:
            self.log(f"rig: {event}: {detail}")

    def _vent(self, flag: int, event: str, detail: str) -> None:
        self.state_flags = P.F_VENTED | flag
        self.active = False
        self.mode = P.M_VENT
        self._event(event, detail)

    # ---- network ----------------------------------------------------------------------------
    def _drain(self, now: float) -> None:
        for pkt, addr in P.receive(self.sock, self.commands):
            if isinstance(pkt, P.ControlPacket):
                self.controls.accepted += 1
                self._control(pkt.action)
                continue
            if not isinstance(pkt, P.CommandPacket):
                self.commands.drop("unexpected kind")
                continue
            if addr != self.peer:
                # a controller (re)connecting numbers its commands afresh: sequence numbers are
                # per sender; the newest sender becomes the one the rig answers
                self.commands.last_seq = -1
            if not self.commands.accept(pkt.seq):
                continue
            self.peer = addr
            self.command_seq = pkt.seq
            if self.state_flags & (P.F_WATCHDOG | P.F_ESTOP):
                continue  # latched: nothing moves until a reset
            if pkt.mode == P.M_VENT:
                if self.active:
                    self._event("vent", "the controller commanded the safe state")
                self.active = False
                self.mode = P.M_VENT
                self.state_flags = P.F_VENTED
                self.last_command_time = now
                self.command_seen_tick = True
                continue
            if not all(np.isfinite(pkt.values)):
                self.commands.drop("non-finite values")
                continue
            self.mode = pkt.mode
            self.cmd[:] = pkt.values
            self.trial, self.sample = pkt.trial, pkt.sample
            self.active = True
            self.state_flags = 0
            self.last_command_time = now
            self.command_seen_tick = True
            if self.last_command_tick is None:
                self.last_command_tick = self.tick

    def _control(self, action: int) -> None:
        if action == P.C_ESTOP:
            if not self.state_flags & P.F_ESTOP:
                self._vent(P.F_ESTOP, "estop", "emergency stop: every muscle vented, latched until a reset")
        elif action == P.C_RESET:
            if self.state_flags & (P.F_ESTOP | P.F_WATCHDOG):
                self.state_flags = P.F_VENTED
                self._event("reset", "latch cleared; vented until new commands arrive")
        elif action == P.C_SHUTDOWN:
            self._event("shutdown", "asked to stop serving")
            self.running = False

    # ---- plant ------------------------------------------------------------------------------
    def _step(self) -> None:
        vented = bool(self.state_flags & P.F_VENTED) or self.mode == P.M_VENT
        k, i = self.trial, self.sample
        if k != self.current_trial:
            self.current_trial = k
            self.arm.plant = self._patient_of(k) if k > 0 else self.mem.plant
        in_trial = 0 < k and 0 <= i < self.mem.n
        vol = self.mem.tau_vol[i] if in_trial else (0.0, 0.0)
        td = self.mem.tau_rep[i] if in_trial else (0.0, 0.0)
        self.arm.step(self.tick, np.zeros(4) if vented else self.cmd, td, vol, vented or self.mode == P.M_HOLD)

    def _sense_and_send(self, now: float) -> None:
        nz, c = self.cfg.noise, self.cfg.contact
        r = self.rng
        nq = r.standard_normal(2) * nz.position_std if nz.position_std > 0 else (0.0, 0.0)
        nqd = r.standard_normal(2) * nz.velocity_std if nz.velocity_std > 0 else (0.0, 0.0)
        nf = r.standard_normal(2) * c.sensor_std if self.cfg.patient.enabled and c.sensor_std > 0 else (0.0, 0.0)
        arm = self.arm
        arm.sense(self.first_sense, float(nq[0]), float(nq[1]), float(nqd[0]), float(nqd[1]), float(nf[0]),
                  float(nf[1]))
        self.first_sense = False
        if self.peer is None:
            return
        values = (*arm.meas[0:4], *arm.x[8:12], *arm.meas[4:6])
        data = P.encode_sensor(self.seq, now, values, self.state_flags, self.command_seq, self.commands.accepted,
                               self.commands.n_dropped, arm.truth())
        self.seq += 1
        try:
            self.sock.sendto(data, self.peer)
        except OSError:
            pass

    # ---- loop -------------------------------------------------------------------------------
    def serve(self, duration: float | None = None, spin: float | None = None) -> None:
        """Serve until a shutdown packet, ``duration`` s, or Ctrl-C (which vents first)."""
        spin = self.cfg.realtime.spin if spin is None else spin
        watchdog = self.cfg.realtime.watchdog
        import gc

        self.running = True
        gc.collect()
        gc.disable()  # no collector pauses between ticks (the rig allocates little)
        t0 = time.perf_counter()
        end = None if duration is None else t0 + duration
        self._event("serving", f"udp://127.0.0.1:{self.port}, period {self.dt * 1e3:g} ms, watchdog "
                    f"{watchdog * 1e3:g} ms, actuator {self.cfg.actuator.kind}")
        try:
            while self.running:
                now = wait_until(t0 + self.tick * self.dt, spin)
                self._drain(now)
                # the watchdog counts the rig's own executed periods without a command: time as
                # the rig lived it, so a pause of the whole machine does not trip it, while a
                # controller that stops (or stalls) while the rig runs does
                if self.last_command_tick is not None and self.command_seen_tick:
                    self.last_command_tick, self.command_seen_tick = self.tick, False
                if self.active and (self.tick - self.last_command_tick) * self.dt > watchdog:
                    self._vent(P.F_WATCHDOG, "watchdog", f"no command for {(self.tick - self.last_command_tick) * self.dt * 1e3:.0f} "
                               f"ms of the rig's periods (> {watchdog * 1e3:g} ms): every muscle vented, latched until a reset")
                if self.tick > 0:
                    self._step()
                self._sense_and_send(now)
                self.tick += 1
                if end is not None and now >= end:
                    break
                # a rig that fell behind by more than five periods (a pause) resynchronises instead of racing
                if time.perf_counter() - (t0 + self.tick * self.dt) > 5 * self.dt:
                    behind = int((time.perf_counter() - t0) / self.dt) - self.tick
                    t0 += behind * self.dt
        except KeyboardInterrupt:
            self._vent(P.F_ESTOP, "estop", "Ctrl-C on the rig: vented")
        finally:
            gc.enable()
            self.sock.close()

    def counters(self) -> dict:
        return {"commands": self.commands.to_dict(), "controls": self.controls.accepted, "sent": self.seq,
                "ticks": self.tick}
