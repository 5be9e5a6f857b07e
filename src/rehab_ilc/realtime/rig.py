"""The simulated rig: the plant of the simulation in real time, behind UDP on 127.0.0.1.

``rehab-ilc rig serve [CONFIG] --port P`` runs :class:`RigServer`. It serves one controller
at a time, in an authenticated session (:mod:`rehab_ilc.realtime.link`): only a client that
holds the rig's secret opens one, and only that session's packets, from that address, with a
valid tag and newer than the last, are acted on; everything else is dropped and counted.
Every control period (absolute deadlines on the monotonic clock) it

1. reads its two sockets (:func:`~rehab_ilc.realtime.link.bind_ports`), each a bounded number
   of datagrams per period: the session port (``PORT + 1``, connected to the session's
   controller, so that the kernel delivers nothing else to it) for the session's commands
   (the newest valid one is applied) and controls; then the handshake port ``PORT``, at most
   :data:`_PUBLIC_BUDGET` datagrams of which at most :data:`_SOURCE_BUDGET` per sender are
   looked at (the rest are dropped unread, counted, and reported once a second as a flood):
   handshakes (HELLO: a second controller is refused while one holds the rig; a controller
   configured for another arm is refused naming the differing fields), and control packets:
   an e-stop from anyone (a separate stop button must always work), a reset or shutdown only
   in an authenticated exchange; each is acknowledged with the rig's flags, and a request
   repeated because its answer was lost gets the same answer again;
2. runs its watchdog: once commands have started, none for ``realtime.watchdog`` s (20 ms by
   default) vents every muscle (zero torque for an ideal actuator) and latches ``F_WATCHDOG``;
   an e-stop does the same with ``F_ESTOP``. Latched, it ignores commands until a reset
   (``rehab-ilc rig reset``), after which it waits vented for new commands;
3. enforces its own limits (``[rig]``): commands beyond its torque or pressure limits are
   clamped (or vent, ``rig.on_excess``), a command in the other actuator's mode is refused,
   and measured angles, velocities beyond its limits or a non-finite reading vent and latch
   ``F_LIMIT``, whatever the controller's supervisor does; so does a contact force above
   ``rig.max_contact_force``. These checks read the sensors' fast channel (angles not
   quantised, the force before the low-pass the controller's measurement goes through), never
   the filtered value it sends for the law. While a session holds the rig, its joint, velocity and force
   limits are the session's own (sent in its HELLO: the controller's ``safety`` limits, a
   therapist's) widened by ``rig.limit_margin`` / ``velocity_margin`` / ``force_margin``,
   within the rig's (:meth:`RigServer.session_limits`);
4. integrates the plant (arm, patient, muscles with the valves' lag and dead time) over the
   period with the command held, with the compiled pieces of the simulation kernel;
5. measures (the simulation's sensor model, its own seeded noise) and sends one sensor packet
   to the session's controller (the measurement, and the fast channel beside it), with its
   flags, the sequence number of the command it applied and its link counters, and its true
   state (a simulated rig can).

Commands carry the trial and sample they belong to: the rig uses them for what the
simulated patient does at that point of the exercise (voluntary torque, stiffness of that
trial). While vented (before the first command, after a watchdog or e-stop) the joint brakes
hold the arm where it is, as a vented rehabilitation arm rests on its brakes or stops, and
release only once the muscles have had time to fill (:class:`~rehab_ilc.realtime.device.Brakes`);
the pressures still follow the valves. Events (sessions, watchdog, e-stop, reset, limits, a
flood at the handshake port, periods the rig itself ran late) are printed and kept in ``events``.
"""

from __future__ import annotations

import math
import os
import secrets
import time
from collections import OrderedDict

import numpy as np

from . import link, packets
from .clock import check_priority, realtime_priority, wait_until

_RECENT_NONCES = 4096  # HELLO nonces remembered (with their answers), to drop replays
_ADMIN_TIMEOUT = 2.0  # s an admin exchange (reset, shutdown) stays open after its WELCOME
# per period: datagrams read from the handshake port, and of them looked at per sender (a
# tag checked costs microseconds: a flood from one sender costs the rig a recvfrom per
# datagram, and only up to the first budget); datagrams read from the session port (only its
# controller's arrive, one per period)
_PUBLIC_BUDGET = 16
_SOURCE_BUDGET = 2
_SESSION_BUDGET = 32
_REPORT_EVERY = 1.0  # s: a flood, or the rig's own late periods, are reported at most this often


def _whose(limit: float, own: float, key: str, margin: str) -> str:
    """A limit in force named as the rig's own (``rig.<key>``) or the session's (its
    ``safety.<key>`` plus ``rig.<margin>``), with its value."""
    if limit == own:
        return f"the rig's rig.{key} = {limit:g}"
    return f"the session's safety.{key} + rig.{margin} = {limit:g}"


class _Session:
    """One controller's session: its id, key, address, the limits it holds the rig to, and what it
    sent."""

    __slots__ = ("id", "key", "addr", "recv", "seq", "bound", "since", "last_valid", "purpose", "limits")

    def __init__(self, sid, key, addr, purpose, now, limits: packets.SessionLimits):
        self.id, self.key, self.addr, self.purpose = sid, key, addr, purpose
        self.limits = limits  # the joint, velocity and force limits enforced while it holds the rig
        self.recv = packets.LinkStats()
        self.seq = 0
        self.bound = False  # a command tagged with the session key arrived from addr
        self.since = now
        self.last_valid = now


class RigServer:
    def __init__(self, cfg, port: int, host: str = "127.0.0.1", log=print, key_file=None):
        from ..simulation.build import float_tuple, patient_params
        from ..simulation.member import Member
        from .device import SimulatedArm

        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"--host: the rig serves 127.0.0.1 only, got {host!r}")
        if not 0 <= port <= 65534:
            raise ValueError(f"--port: must be in 0..65534 (a session uses PORT + 1), got {port}")
        self.cfg = cfg
        self.mem = Member(cfg)
        self.dt = cfg.simulation.dt
        self._patient_of = lambda k: self.mem.plant._replace(
            patient=float_tuple(patient_params(cfg, self.mem.factors[min(max(k, 1), len(self.mem.factors)) - 1]))
        )
        # the arm as SimulatedDevice steps it; its brakes hold it while vented and until the
        # muscles have filled
        self.arm = SimulatedArm(cfg, self.mem)
        # a rig starts at rest on its brakes (the simulation's first state may be moving: the
        # paper's exercise starts at speed)
        self.arm.x[2:4] = 0.0
        self.arm.x[6:8] = 0.0
        self.pam = cfg.actuator.kind == "pam"
        r = cfg.rig
        self.max_torque = [float(v) for v in r.max_torque]
        self.max_pressure = float(r.max_pressure if r.max_pressure is not None else cfg.actuator.max_pressure)
        # its own joint, velocity and contact force limits; a session narrows them (session_limits)
        self.own_limits = packets.SessionLimits.of(r)
        self.cmd = np.zeros(4)
        self.rng = np.random.default_rng(cfg.realtime.seed)
        self.description = link.describe(cfg)
        # the handshake port (HELLOs, admin exchanges, the public e-stop) and the session port
        # beside it, connected to each session's controller from its WELCOME on
        self.sock, self.session_sock = link.bind_ports(port)
        self.port = self.sock.getsockname()[1]
        # the secret: an existing key file given by path or environment is used; otherwise a new
        # one, removed again when the rig stops
        self.key_path = link.key_path(self.port, key_file)
        explicit = key_file is not None or os.environ.get(link.KEY_ENV)
        if explicit and self.key_path.exists():
            self.key = link.load_key(self.key_path)
            self.owns_key = False
        else:
            self.key = link.create_key(self.key_path)
            self.owns_key = not explicit
        self.link = packets.LinkStats()  # every packet received: accepted commands, drops by reason
        self.controls = 0  # control packets acted on
        self.clamped = 0  # commands clamped to the rig's limits
        self.session: _Session | None = None
        self.admin: OrderedDict[int, _Session] = OrderedDict()
        # HELLO nonces seen, each with (its address, the answer sent, the session it opened or
        # None): the same client asking again before its session started gets the same answer
        self.nonces: OrderedDict[bytes, tuple | None] = OrderedDict()
        # the last control acted on: (socket, address, the packet, its nonce, its action, when); a
        # copy of it from the same address (its ACK was lost) is acknowledged again with the rig's
        # flags as they are then, and is not acted on again
        self.last_control: tuple | None = None
        # what the handshake port dropped over its senders' budgets since the last report
        self.flood: dict = {}
        self.flood_full = 0  # periods whose read budget of the handshake port was used up
        self.flood_since = 0.0
        self.late_periods = 0  # the rig's own periods run late since the last report, and how late
        self.late_worst = 0.0
        self.late_since = 0.0
        self.sessions = 0  # sessions opened
        self.state_flags = packets.F_VENTED
        self.active = False  # commands have started (the watchdog is armed)
        self.last_command_tick: int | None = None  # set with active, at the first command
        self.command_seen_tick = False
        self.command_seq = 0
        self.mode = packets.M_VENT
        self.trial, self.sample = 0, 0
        self.current_trial: int | None = None
        self.events: list[dict] = []
        self.log = log
        self.running = False
        self.first_sense = True
        self.tick = 0
        self.arm.warm_up()  # the compiled pieces loaded before the first tick

    def _event(self, event: str, detail: str) -> None:
        e = {"tick": self.tick, "time": self.tick * self.dt, "event": event, "detail": detail}
        self.events.append(e)
        if self.log:
            self.log(f"rig: {event}: {detail}")

    def _safe_state(self, flags: int) -> None:
        """Every muscle vented (zero torque), the watchdog disarmed; ``flags`` besides F_VENTED."""
        self.state_flags = packets.F_VENTED | flags
        self.active = False
        self.mode = packets.M_VENT

    def _vent(self, flag: int, event: str, detail: str) -> None:
        self._safe_state(flag)
        self._event(event, detail)

    def _verified(self, h, data, key):
        """The packet of ``data`` if its tag is right under ``key`` and it decodes; else None,
        the drop counted with its reason."""
        if not packets.authentic(data, key, h.length):
            self.link.drop("bad tag")
            return None
        pkt, why = packets.decode(h, data)
        if pkt is None:
            self.link.drop(why)
        return pkt

    # ---- network ----------------------------------------------------------------------------
    def _send(self, data: bytes, addr, sock=None) -> None:
        try:
            (sock or self.sock).sendto(data, addr)
        except OSError:
            pass

    def _drain(self, now: float) -> None:
        """One period's reads: the session port, then the handshake port, each bounded (the
        module's step 1)."""
        for data, addr in packets.datagrams(self.session_sock, _SESSION_BUDGET):
            h, why = packets.header(data)
            if h is None:
                self.link.drop(why)
            elif h.kind == packets.CONTROL and self._repeated(data, addr):
                pass
            elif (
                h.kind in (packets.COMMAND, packets.CONTROL)
                and self.session is not None
                and h.session == self.session.id
            ):
                self._session_packet(h, data, addr, now, self.session)
            else:
                self.link.drop("no such session" if h.kind in (packets.COMMAND, packets.CONTROL) else "unexpected kind")
        per_sender: dict = {}
        n = 0
        for data, addr in packets.datagrams(self.sock, _PUBLIC_BUDGET):
            n += 1
            k = per_sender[addr] = per_sender.get(addr, 0) + 1
            if k > _SOURCE_BUDGET:
                self.link.drop("over its sender's budget")
                self.flood[addr] = self.flood.get(addr, 0) + 1
                continue
            h, why = packets.header(data)
            if h is None:
                self.link.drop(why)
            elif h.kind == packets.HELLO:
                self._hello(h, data, addr, now)
            elif h.kind == packets.CONTROL and h.session == 0:
                self._public_control(h, data, addr)
            elif h.kind == packets.CONTROL and self._repeated(data, addr):
                pass
            elif h.kind == packets.CONTROL and h.session in self.admin:
                self._session_packet(h, data, addr, now, self.admin[h.session])
            elif h.kind == packets.COMMAND and self.session is not None and h.session == self.session.id:
                self.link.drop("a session's packet at the handshake port")
            else:
                self.link.drop("no such session" if h.kind in (packets.COMMAND, packets.CONTROL) else "unexpected kind")
        if n == _PUBLIC_BUDGET:
            self.flood_full += 1
        if (self.flood or self.flood_full) and now - self.flood_since >= _REPORT_EVERY:
            self._report_flood(now)

    def _report_flood(self, now: float) -> None:
        """A flood at the handshake port, once per :data:`_REPORT_EVERY`: what was dropped
        unread, from whom."""
        dropped = sum(self.flood.values())
        if dropped:
            addr, most = max(self.flood.items(), key=lambda kv: kv[1])
            self._event(
                "flood",
                f"{dropped} datagrams at the handshake port dropped unread over their senders' budget of "
                f"{_SOURCE_BUDGET} per period in the last {now - self.flood_since:.1f} s, {most} of them from "
                f"{addr[0]}:{addr[1]} ({len(self.flood)} senders); its read budget of {_PUBLIC_BUDGET} per period "
                f"was used up in {self.flood_full} periods (the kernel drops what does not fit its queue); "
                "the session port is not affected",
            )
        self.flood.clear()
        self.flood_full = 0
        self.flood_since = now

    def _repeated(self, data, addr) -> bool:
        """Whether ``data`` from ``addr`` is the last control acted on, again (its ACK was lost):
        then its ACK goes back (same nonce and action, the rig's flags as they are now: a latch
        set since then shows) and nothing is done again."""
        last = self.last_control
        if last is None or data != last[2] or addr != last[1]:
            return False
        if time.monotonic() - last[5] > _ADMIN_TIMEOUT:
            self.last_control = None
            return False
        self.link.drop("request repeated: acknowledged again")
        self._send(packets.encode_ack(self.key, time.monotonic(), last[3], last[4], self.state_flags), addr, last[0])
        return True

    def _session_packet(self, h, data, addr, now, s: _Session) -> None:
        """A COMMAND or CONTROL of session ``s`` (the session's, or an admin exchange's): acted
        on only from its own address, with its key's tag, newer than the last."""
        if addr != s.addr:
            self.link.drop("from another address")
            return
        pkt = self._verified(h, data, s.key)
        if pkt is None:
            return
        if not s.recv.accept(h.seq):
            self.link.drop("out of order or replayed")
            return
        s.last_valid = now
        if isinstance(pkt, packets.ControlPacket):
            self._session_control(s, pkt, data)
            return
        if not s.bound:
            s.bound = True
            self.sessions += 1
            lim = s.limits
            self._event(
                "session",
                f"controller at {addr[0]}:{addr[1]} holds the rig (session {s.id:08x}); its limits: joints "
                f"[{lim.joint_min[0]:g}, {lim.joint_max[0]:g}] and [{lim.joint_min[1]:g}, {lim.joint_max[1]:g}] rad, "
                f"{lim.max_velocity:g} rad/s, {lim.max_contact_force:g} N",
            )
        self._command(pkt, now)

    def _command(self, pkt, now) -> None:
        self.link.accepted += 1
        self.command_seq = pkt.seq
        if self.state_flags & packets.F_LATCHED:
            return  # latched: nothing moves until a reset
        if pkt.mode == packets.M_VENT:
            if self.active:
                self._event("vent", "the controller commanded the safe state")
            self._safe_state(0)
            self.command_seen_tick = True
            return
        values = pkt.values
        if not all(math.isfinite(v) for v in values):
            self.link.drop("non-finite values")
            return
        if pkt.mode == packets.M_PRESSURE and not self.pam or pkt.mode == packets.M_TORQUE and self.pam:
            self.link.drop("mode of another actuator")
            return
        clamped = self._clamp(pkt.mode, values)
        if clamped and self.cfg.rig.on_excess == "vent":
            self._vent(
                packets.F_LIMIT,
                "limit",
                f"command {[round(v, 4) for v in values]} beyond the rig's limits "
                f"(rig.max_torque {self.max_torque} N m, rig.max_pressure {self.max_pressure:g} bar): "
                f"vented, latched until a reset",
            )
            return
        self.mode = pkt.mode
        self.trial, self.sample = pkt.trial, pkt.sample
        self.active = True
        self.state_flags = packets.F_CLAMPED if clamped else 0
        self.command_seen_tick = True
        if self.last_command_tick is None:
            self.last_command_tick = self.tick

    def _clamp(self, mode, values) -> bool:
        """Copy ``values`` into the held command within the rig's limits; True if any was beyond."""
        c = self.cmd
        out = False
        if mode == packets.M_PRESSURE:
            for i in range(4):
                v = min(max(values[i], 0.0), self.max_pressure)
                out |= v != values[i]
                c[i] = v
        else:
            for i in range(2):
                lim = self.max_torque[i]
                v = min(max(values[i], -lim), lim)
                out |= v != values[i]
                c[i] = v
            c[2] = c[3] = 0.0
        if out:
            self.clamped += 1
        return out

    def _public_control(self, h, data, addr) -> None:
        """Session 0: the e-stop, from anyone; acknowledged (tagged with the secret, the nonce
        echoed) so the sender knows the rig is vented and latched."""
        pkt, why = packets.decode(h, data)
        if pkt is None:
            self.link.drop(why)
            return
        if pkt.action != packets.C_ESTOP:
            self.link.drop("control outside an authenticated exchange")
            return
        self.controls += 1
        if not self.state_flags & packets.F_ESTOP:
            self._vent(
                packets.F_ESTOP,
                "estop",
                f"emergency stop from {addr[0]}:{addr[1]}: every muscle vented, latched until a reset",
            )
        self._send(packets.encode_ack(self.key, time.monotonic(), pkt.nonce, pkt.action, self.state_flags), addr)

    def _session_control(self, s: _Session, pkt, data: bytes) -> None:
        self.controls += 1
        a = pkt.action
        if a == packets.C_ESTOP:
            if not self.state_flags & packets.F_ESTOP:
                self._vent(packets.F_ESTOP, "estop", "emergency stop: every muscle vented, latched until a reset")
        elif a == packets.C_RESET:
            if self.state_flags & packets.F_LATCHED:
                self._safe_state(0)
                self._event("reset", "latch cleared; vented until new commands arrive")
        elif a == packets.C_SHUTDOWN:
            if self.active:
                self._vent(0, "vent", "shutdown: every muscle vented")
            self._event("shutdown", "asked to stop serving")
            self.running = False
        elif a == packets.C_BYE:
            if s is self.session:
                self._end_session("the controller ended its session")
        # the session's controls come and go at the session port, an admin exchange's at the handshake port
        sock = self.sock if s.purpose == packets.H_ADMIN else self.session_sock
        ack = packets.encode_ack(self.key, time.monotonic(), pkt.nonce, a, self.state_flags)
        self._send(ack, s.addr, sock)
        self.last_control = (sock, s.addr, bytes(data), pkt.nonce, a, time.monotonic())
        if s.purpose == packets.H_ADMIN:
            self.admin.pop(s.id, None)  # an admin exchange carries one request

    def _end_session(self, why: str) -> None:
        s = self.session
        self.session = None
        if self.active:
            self._safe_state(self.state_flags & packets.F_LATCHED)
        if s is not None and s.bound:
            self._event("session_end", f"session {s.id:08x}: {why}")

    # one piece: the handshake's checks in the order the rig answers them (replay, key, limits, busy), each an answer
    def _hello(self, h, data, addr, now) -> None:
        pkt = self._verified(h, data, self.key)
        if pkt is None:
            return
        fresh = pkt.nonce not in self.nonces
        seen = self.nonces.get(pkt.nonce)
        if abs(now - pkt.stamp) <= link.HELLO_MAX_AGE and seen is not None and self._asks_again(seen, addr):
            # the same client again (its answer was lost): the same answer, nothing opened anew
            self.link.drop("hello repeated: answered again")
            self._send(seen[1], addr)
            return
        if abs(now - pkt.stamp) > link.HELLO_MAX_AGE or not fresh:
            self.link.drop("stale or replayed hello")
            return
        self.nonces[pkt.nonce] = None
        if len(self.nonces) > _RECENT_NONCES:
            self.nonces.popitem(last=False)
        stamp = time.monotonic()
        if pkt.purpose == packets.H_SESSION:
            s = self.session
            if s is not None and s.bound and now - s.last_valid > self.cfg.rig.session_timeout:
                self._end_session(f"nothing valid for {now - s.last_valid:.2f} s (rig.session_timeout)")
                s = None
            if s is not None and s.bound:
                self._answer(
                    pkt.nonce,
                    packets.encode_refuse(
                        self.key,
                        stamp,
                        pkt.nonce,
                        packets.R_BUSY,
                        f"the rig is serving another controller (at {s.addr[0]}:{s.addr[1]}, "
                        f"for {now - s.since:.1f} s); one controller at a time",
                    ),
                    addr,
                )
                self._event("refused", f"a second controller at {addr[0]}:{addr[1]}: the rig is busy")
                return
            diff = link.differences(self.description, pkt.description)
            if diff:
                self._answer(
                    pkt.nonce,
                    packets.encode_refuse(
                        self.key,
                        stamp,
                        pkt.nonce,
                        packets.R_MISMATCH,
                        "the rig and the controller are configured for different arms: " + "; ".join(diff),
                    ),
                    addr,
                )
                self._event("refused", f"controller at {addr[0]}:{addr[1]} configured differently: {'; '.join(diff)}")
                return
            problem = pkt.limits.problem()
            limits = self.session_limits(pkt.limits)
            if problem is None and not all(limits.joint_min[j] < limits.joint_max[j] for j in range(2)):
                problem = (
                    f"the session's joint range [{list(pkt.limits.joint_min)}, {list(pkt.limits.joint_max)}] "
                    f"(safety.joint_min/joint_max) lies outside the rig's "
                    f"[{list(self.own_limits.joint_min)}, {list(self.own_limits.joint_max)}] (rig.joint_min/joint_max)"
                )
            if problem is not None:
                self._answer(
                    pkt.nonce, packets.encode_refuse(self.key, stamp, pkt.nonce, packets.R_LIMITS, problem), addr
                )
                self._event("refused", f"controller at {addr[0]}:{addr[1]}: {problem}")
                return
        else:
            limits = self.own_limits  # an admin exchange moves nothing
        sid = 0
        while sid == 0 or sid in self.admin or (self.session is not None and sid == self.session.id):
            sid = secrets.randbits(32)
        rig_nonce = os.urandom(packets.NONCE_SIZE)
        s = _Session(
            sid, packets.MacKey(link.session_key(self.key, pkt.nonce, rig_nonce, sid)), addr, pkt.purpose, now, limits
        )
        if pkt.purpose == packets.H_SESSION:
            # an unconfirmed session (a WELCOME not yet answered) does not hold the rig: a new
            # HELLO replaces it, and no sensor packet goes out before it is bound. The session
            # port hears this client alone from now on (connected: the kernel drops the rest)
            self.session = s
            try:
                self.session_sock.connect(addr)
            except OSError:
                pass
            # connect() filters what arrives from now on; what others queued before stays queued
            # and would take the first periods' reads: drop it unread (the kernel bounds it)
            for _ in packets.datagrams(self.session_sock):
                self.link.drop("at the session port before its session")
        else:
            self.admin[sid] = s
            while self.admin and (len(self.admin) > 16 or now - next(iter(self.admin.values())).since > _ADMIN_TIMEOUT):
                self.admin.popitem(last=False)
        welcome = packets.encode_welcome(self.key, sid, stamp, pkt.nonce, rig_nonce, self.description, limits)
        self._answer(pkt.nonce, welcome, addr, s)

    def _answer(self, nonce: bytes, reply: bytes, addr, s: _Session | None = None) -> None:
        """Send a HELLO's answer and remember it with the nonce, for the client asking again."""
        self.nonces[nonce] = (addr, reply, s)
        self._send(reply, addr)

    def _asks_again(self, seen, addr) -> bool:
        """Whether a HELLO whose nonce was answered before (``seen``: its address, answer,
        session) is the same client asking again: from the same address, and the session it
        opened has not started (bound by a command, replaced, or its one request made)."""
        if seen is None or seen[0] != addr:
            return False
        s = seen[2]
        if s is None:
            return True  # a refusal: the same again
        if s.purpose == packets.H_SESSION:
            return not s.bound and self.session is s
        return self.admin.get(s.id) is s

    # ---- plant ------------------------------------------------------------------------------
    def _step(self) -> None:
        vented = bool(self.state_flags & packets.F_VENTED) or self.mode == packets.M_VENT
        k, i = self.trial, self.sample
        if k != self.current_trial:
            self.current_trial = k
            self.arm.plant = self._patient_of(k) if k > 0 else self.mem.plant
        in_trial = 0 < k and 0 <= i < self.mem.n
        vol = self.mem.tau_vol[i] if in_trial else (0.0, 0.0)
        td = self.mem.tau_rep[i] if in_trial else (0.0, 0.0)
        self.arm.step(self.tick, np.zeros(4) if vented else self.cmd, td, vol, vented or self.mode == packets.M_HOLD)

    def session_limits(self, asked: packets.SessionLimits) -> packets.SessionLimits:
        """What the rig enforces for a session that asked for ``asked``: its own limits, narrowed
        to the session's widened by ``rig.limit_margin`` (rad), ``rig.velocity_margin`` (rad/s)
        and ``rig.force_margin`` (N). A session can narrow them, never widen them.

        Parameters
        ----------
        asked : SessionLimits
            The limits of the session's HELLO (the controller's ``safety`` limits).

        Returns
        -------
        SessionLimits
            The limits in force while the session holds the rig.
        """
        r, own = self.cfg.rig, self.own_limits
        return packets.SessionLimits(
            tuple(max(own.joint_min[j], asked.joint_min[j] - r.limit_margin) for j in range(2)),
            tuple(min(own.joint_max[j], asked.joint_max[j] + r.limit_margin) for j in range(2)),
            min(own.max_velocity, asked.max_velocity + r.velocity_margin),
            min(own.max_contact_force, asked.max_contact_force + r.force_margin),
        )

    def _check_limits(self) -> None:
        """The joint, velocity and contact force limits in force (the bound session's, else the
        rig's own), on what the rig's sensors read on their fast channel (angles and velocities
        before quantisation, the force before the low-pass it filters the controller's with:
        core.plant.sense_raw), so that no quantum or filter setting hides a limit from the rig:
        vent and latch, naming the limit and whose it is."""
        if self.state_flags & packets.F_LATCHED:
            return
        m = self.arm.meas[6:12]  # the raw channel: q (2), qd (2), F (2)
        s = self.session
        own = self.own_limits
        lim = s.limits if s is not None and s.bound else own
        for j in range(2):
            q, qd = float(m[j]), float(m[2 + j])
            if not (math.isfinite(q) and math.isfinite(qd)):
                self._vent(
                    packets.F_LIMIT,
                    "limit",
                    f"joint {j + 1} reads a non-finite angle or velocity: sensor fault, vented, latched until a reset",
                )
                return
            if not lim.joint_min[j] <= q <= lim.joint_max[j]:
                lo, hi = lim.joint_min[j], lim.joint_max[j]
                rigs = (lo, hi) == (own.joint_min[j], own.joint_max[j])
                whose = (
                    "the rig's (rig.joint_min/joint_max)"
                    if rigs
                    else "the session's (its safety.joint_min/joint_max widened by rig.limit_margin, within the rig's)"
                )
                self._vent(
                    packets.F_LIMIT,
                    "limit",
                    f"joint {j + 1} angle {q:.4g} rad outside {whose} [{lo:g}, {hi:g}]: vented, latched until a reset",
                )
                return
            if abs(qd) > lim.max_velocity:
                whose = _whose(lim.max_velocity, own.max_velocity, "max_velocity", "velocity_margin")
                self._vent(
                    packets.F_LIMIT,
                    "limit",
                    f"joint {j + 1} velocity {qd:.4g} rad/s above {whose}: vented, latched until a reset",
                )
                return
        # the contact force's magnitude, as the supervisor checks it (a NaN fails the test too)
        fn = math.hypot(float(m[4]), float(m[5]))
        if not fn <= lim.max_contact_force:
            whose = _whose(lim.max_contact_force, own.max_contact_force, "max_contact_force", "force_margin")
            self._vent(
                packets.F_LIMIT,
                "limit",
                f"contact force {fn:.4g} N above {whose}: vented, latched until a reset"
                if math.isfinite(fn)
                else "the force sensor reads a non-finite force: sensor fault, vented, latched until a reset",
            )

    def _sense_and_send(self, now: float) -> None:
        nz, c = self.cfg.noise, self.cfg.contact
        r = self.rng
        nq = r.standard_normal(2) * nz.position_std if nz.position_std > 0 else (0.0, 0.0)
        nqd = r.standard_normal(2) * nz.velocity_std if nz.velocity_std > 0 else (0.0, 0.0)
        nf = r.standard_normal(2) * c.sensor_std if self.cfg.patient.enabled and c.sensor_std > 0 else (0.0, 0.0)
        arm = self.arm
        arm.sense(
            self.first_sense, float(nq[0]), float(nq[1]), float(nqd[0]), float(nqd[1]), float(nf[0]), float(nf[1])
        )
        self.first_sense = False
        self._check_limits()
        s = self.session
        if s is None or not s.bound:
            return
        values = (*arm.meas[0:4], *arm.x[8:12], *arm.meas[4:6])
        data = packets.encode_sensor(
            s.key,
            s.id,
            s.seq,
            now,
            values,
            arm.meas[6:12],
            self.state_flags,
            (self.command_seq, self.link.accepted, self.link.n_dropped),
            arm.truth(),
        )
        s.seq += 1
        self._send(data, s.addr, self.session_sock)

    # ---- loop -------------------------------------------------------------------------------
    def serve(self, duration: float | None = None, spin: float | None = None) -> None:
        """Serve until a shutdown packet, ``duration`` s, Ctrl-C or SIGTERM (which vent first).

        Parameters
        ----------
        duration : float, optional
            How long to serve (s, > 0); None: until stopped.
        spin : float, optional
            The busy wait before each period's deadline (s); None: ``realtime.spin``.

        Raises
        ------
        ValueError
            ``duration`` is not a finite number above 0.
        PriorityError
            ``realtime.priority`` cannot be had in this process.
        """
        import gc
        import signal
        import threading

        if duration is not None and not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"--duration: a number of seconds > 0, got {duration}")
        check_priority(self.cfg.realtime.priority)  # before anything changes: a refusal leaves all as it was
        spin = self.cfg.realtime.spin if spin is None else spin
        watchdog = self.cfg.realtime.watchdog
        self.running = True
        terminated = []
        previous = None
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGTERM, lambda *_: terminated.append(True))
        gc.collect()
        gc.disable()  # no collector pauses between ticks (the rig allocates little)
        with realtime_priority(self.cfg.realtime.priority):
            self._serve_loop(duration, spin, watchdog, terminated, previous)

    def _serve_loop(self, duration, spin, watchdog, terminated, previous) -> None:
        import gc
        import signal

        t0 = time.perf_counter()
        end = None if duration is None else t0 + duration
        self._event(
            "serving",
            f"udp://127.0.0.1:{self.port} (sessions at port {link.session_port(self.port)}), period "
            f"{self.dt * 1e3:g} ms, watchdog {watchdog * 1e3:g} ms, actuator {self.cfg.actuator.kind}, "
            f"key {self.key_path}",
        )
        try:
            while self.running:
                now = wait_until(t0 + self.tick * self.dt, spin)
                mono = time.monotonic()
                self._drain(mono)
                if terminated:
                    raise KeyboardInterrupt
                # the watchdog counts the rig's own executed periods without a command: time as
                # the rig lived it, so a pause of the whole machine does not trip it, while a
                # controller that stops (or stalls) while the rig runs does
                if self.last_command_tick is not None and self.command_seen_tick:
                    self.last_command_tick, self.command_seen_tick = self.tick, False
                if (
                    self.active
                    and self.last_command_tick is not None  # set when active was
                    and (self.tick - self.last_command_tick) * self.dt > watchdog
                ):
                    self._vent(
                        packets.F_WATCHDOG,
                        "watchdog",
                        f"no command for {(self.tick - self.last_command_tick) * self.dt * 1e3:.0f} "
                        f"ms of the rig's periods (> {watchdog * 1e3:g} ms): every muscle vented, latched until a "
                        "reset",
                    )
                s = self.session
                if s is not None and s.bound and mono - s.last_valid > self.cfg.rig.session_timeout:
                    self._end_session(f"nothing valid for {mono - s.last_valid:.2f} s (rig.session_timeout)")
                if self.tick > 0:
                    self._step()
                self._sense_and_send(now)
                self.tick += 1
                if end is not None and now >= end:
                    break
                # a rig that fell behind by more than five periods (a pause) resynchronises instead of
                # racing; said in its log (once a second at most), since its watchdog counts the
                # periods it ran and so does not vent for a pause of the rig itself
                late = time.perf_counter() - (t0 + self.tick * self.dt)
                if late > 5 * self.dt:
                    behind = int((time.perf_counter() - t0) / self.dt) - self.tick
                    t0 += behind * self.dt
                    self.late_periods += behind
                    self.late_worst = max(self.late_worst, late)
                if self.late_periods and mono - self.late_since >= _REPORT_EVERY:
                    self._event(
                        "late",
                        f"the rig ran {self.late_periods} periods late in the last {mono - self.late_since:.1f} s "
                        f"(at worst {self.late_worst * 1e3:.0f} ms: this machine or the rig paused) and skipped them; "
                        "its watchdog counts the periods it runs, so it did not vent for this",
                    )
                    self.late_periods, self.late_worst = 0, 0.0
                if not self.late_periods:
                    self.late_since = mono
        except KeyboardInterrupt:
            self._vent(packets.F_ESTOP, "estop", ("SIGTERM" if terminated else "Ctrl-C") + " on the rig: vented")
        finally:
            gc.enable()
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
            self.close()
            if self.owns_key:
                try:
                    self.key_path.unlink()
                except OSError:
                    pass

    def close(self) -> None:
        """Close both sockets."""
        self.sock.close()
        self.session_sock.close()

    def counters(self) -> dict:
        return {
            "link": self.link.to_dict(),
            "controls": self.controls,
            "clamped": self.clamped,
            "sessions": self.sessions,
            "ticks": self.tick,
        }
