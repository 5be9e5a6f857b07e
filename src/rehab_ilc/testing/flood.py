"""A flood of wrong-key HELLOs at the rig, from another local user, for tests and benchmarks of
the link under load (not for applications).

The attacker cannot read the rig's key: its HELLOs carry random tags. It sends ``rate`` per
second to the rig's handshake port and a tenth as many to its session port, for at most
``seconds`` or until SIGTERM, and prints ``flooding`` when it starts and ``SENT SECONDS`` at the
end. It runs as ``nobody`` when this process is root (:mod:`rehab_ilc.testing.unprivileged`),
with the standard library only. ``nice``: its niceness. A process that takes the CPU from the
rig at the same priority delays it as any load does, whatever it sends; at niceness 19 it
floods with the CPU the machine has to spare, and what is measured is the link. ``anywhere``:
it may run on every core, not only on those of the process that starts it (which it inherits
otherwise)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

from ..realtime import link, packets
from . import unprivileged

_CODE = """
import os, signal, socket, time
# the normal scheduler, whatever the starting process ran under: another user's process has no
# real-time priority
os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
os.nice({nice})
if {anywhere}:  # on any core the scheduler likes, not only those of the process that started it
    os.sched_setaffinity(0, range(os.cpu_count()))
packets = [bytes.fromhex(h) for h in {packets!r}]
port, rate, seconds = {port}, {rate}, {seconds}
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
hand, sess = ("127.0.0.1", port), ("127.0.0.1", port + 1)
print("flooding", flush=True)
t0 = time.monotonic()
n = 0
while not stop and time.monotonic() - t0 < seconds:
    due = min(int((time.monotonic() - t0) * rate), n + 2000)  # a slow machine: behind, not stuck
    while n < due:
        try:
            s.sendto(packets[n % len(packets)], sess if n % 10 == 9 else hand)
        except OSError:
            pass
        n += 1
    time.sleep(0.0002)
print(n, time.monotonic() - t0, flush=True)
"""


class Flood:
    """The flood at the rig on ``port`` (see the module); :meth:`stop` ends it and returns
    ``(datagrams sent, seconds)``.

    Parameters
    ----------
    port : int
        The rig's handshake port (its session port is ``port + 1``).
    description : Description
        What the HELLOs claim to be configured as (:func:`rehab_ilc.realtime.link.describe`);
        their key, and so their tag, is random.
    rate : int, optional
        Datagrams per second, over both ports (one in ten to the session port).
    seconds : float, optional
        The longest the flood runs (s), if :meth:`stop` does not end it first.
    nice : int, optional
        The flooding process's niceness (19: only the CPU the machine has to spare).
    anywhere : bool, optional
        Let it run on every core, not only on those of this process (which it inherits
        otherwise).

    Raises
    ------
    RuntimeError
        The flooding process did not start.
    """

    def __init__(
        self,
        port: int,
        description,
        rate: int = 100_000,
        seconds: float = 600.0,
        nice: int = 19,
        anywhere: bool = False,
    ):
        hellos = [
            packets.encode_hello(
                os.urandom(link.KEY_SIZE), time.monotonic(), packets.H_SESSION, os.urandom(16), description
            ).hex()
            for _ in range(16)
        ]
        code = _CODE.format(
            nice=int(nice),
            anywhere=bool(anywhere),
            packets=hellos,
            port=int(port),
            rate=int(rate),
            seconds=float(seconds),
        )
        self.as_nobody = os.geteuid() == 0 and unprivileged.reason_unavailable() is None
        if self.as_nobody:
            self.proc = unprivileged.popen_as_nobody(code, stdout=subprocess.PIPE, text=True)
        else:
            self.proc = subprocess.Popen([sys.executable, "-I", "-c", code], stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        if self.proc.stdout.readline().strip() != "flooding":
            self.proc.kill()
            raise RuntimeError("the flood did not start")

    def stop(self) -> tuple[int, float]:
        """End the flood (SIGTERM) and wait for its process.

        Returns
        -------
        tuple of (int, float)
            The datagrams sent and the seconds the flood ran.
        """
        assert self.proc.stdout is not None
        try:
            self.proc.terminate()
            sent, seconds = self.proc.stdout.readline().split()
            return int(sent), float(seconds)
        finally:
            if self.proc.poll() is None:
                try:
                    self.proc.wait(10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(10)
            self.proc.stdout.close()
