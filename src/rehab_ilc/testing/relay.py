"""A UDP relay on 127.0.0.1 between a controller and the rig, for tests of what a slow or lossy
link does (not for applications): it listens on a pair of ports as a rig does (``P`` for
handshakes, ``P + 1`` for the session, :func:`~rehab_ilc.realtime.link.bind_ports`) and
forwards each datagram to the rig's pair and back, after ``delay`` s each way, unless
``drop(data, to_rig)`` says to drop it. The rig sees one address, the relay's."""

from __future__ import annotations

import heapq
import itertools
import select
import socket
import threading
import time

from ..realtime import link, packets


class Relay:
    """Forwards between a controller at ``udp://127.0.0.1:{port}`` and the rig at ``rig_port``.

    The relay runs in a daemon thread from construction until :meth:`close`; ``port`` and
    ``url`` are where the controller connects, ``forwarded`` counts the datagrams sent on and
    ``dropped`` lists the kinds of those dropped (0 for one that is not a packet of the
    protocol).

    Parameters
    ----------
    rig_port : int
        The rig's handshake port (its session port is ``rig_port + 1``).
    delay : float, optional
        How long each datagram is held before it is forwarded (s), each way.
    drop : callable, optional
        ``drop(data, to_rig)``: True to drop the datagram ``data`` (bytes), going to the rig
        when ``to_rig`` is True and from it otherwise; None drops nothing.
    """

    def __init__(self, rig_port: int, delay: float = 0.0, drop=None):
        self.rig_port, self.delay, self.drop = rig_port, delay, drop
        self.front = link.bind_ports(0, (1 << 20, 1 << 20))  # what the controller talks to
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # what the rig hears from
        self.back.bind(("127.0.0.1", 0))
        self.back.setblocking(False)
        self.port = self.front[0].getsockname()[1]
        self.url = f"udp://127.0.0.1:{self.port}"
        self.client = None
        self.dropped: list[int] = []  # the kinds of the datagrams dropped
        self.forwarded = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        queue: list = []
        order = itertools.count()
        socks = [*self.front, self.back]
        while not self._stop.is_set():
            now = time.monotonic()
            while queue and queue[0][0] <= now:
                _, _, sock, data, target = heapq.heappop(queue)
                try:
                    sock.sendto(data, target)
                    self.forwarded += 1
                except OSError:
                    pass
            timeout = 0.01 if not queue else max(0.0, min(0.01, queue[0][0] - now))
            ready, _, _ = select.select(socks, [], [], timeout)
            for sock in ready:
                for data, addr in packets.datagrams(sock, 256):
                    to_rig = sock is not self.back
                    if to_rig:
                        self.client = addr
                        out, target = self.back, ("127.0.0.1", self.rig_port + (sock is self.front[1]))
                    elif self.client is None:
                        continue
                    else:
                        out, target = self.front[addr[1] != self.rig_port], self.client
                    if self.drop is not None and self.drop(data, to_rig):
                        h, _ = packets.header(data)
                        self.dropped.append(h.kind if h is not None else 0)
                        continue
                    heapq.heappush(queue, (time.monotonic() + self.delay, next(order), out, data, target))

    def close(self) -> None:
        """Stop the relay's thread (waiting up to 5 s) and close its sockets."""
        self._stop.set()
        self._thread.join(5)
        for s in (*self.front, self.back):
            s.close()


def drop_first(kind: int):
    """A ``drop`` for :class:`Relay`: the first datagram of ``kind`` from the rig, once.

    Parameters
    ----------
    kind : int
        The packet kind (``rehab_ilc.realtime.packets``, e.g. ``packets.WELCOME``) whose first
        datagram from the rig is dropped.

    Returns
    -------
    callable
        ``drop(data, to_rig) -> bool``, for :class:`Relay`'s ``drop``.
    """
    done: list[bool] = []

    def drop(data, to_rig):
        if to_rig or done:
            return False
        h, _ = packets.header(data)
        if h is not None and h.kind == kind:
            done.append(True)
            return True
        return False

    return drop


class RelayProcess:
    """:class:`Relay` in a process of its own (``python -m rehab_ilc.testing.relay RIG_PORT
    DELAY``), so that a session in this process does not share the interpreter with it.

    Parameters
    ----------
    rig_port : int
        The rig's handshake port (its session port is ``rig_port + 1``).
    delay : float, optional
        How long each datagram is held before it is forwarded (s), each way; nothing is
        dropped.

    Raises
    ------
    RuntimeError
        The relay's process did not start.
    """

    def __init__(self, rig_port: int, delay: float = 0.0):
        import subprocess
        import sys

        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rehab_ilc.testing.relay", str(int(rig_port)), repr(float(delay))],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().split()
        if len(line) != 2 or line[0] != "relay":
            self.proc.kill()
            raise RuntimeError("the relay did not start")
        self.port = int(line[1])
        self.url = f"udp://127.0.0.1:{self.port}"

    def close(self) -> None:
        """End the relay's process (SIGTERM) and wait for it."""
        self.proc.terminate()
        self.proc.wait(10)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def main(argv=None) -> None:
    """Run a :class:`Relay` until SIGTERM, printing ``relay PORT`` once it listens.

    Parameters
    ----------
    argv : list of str, optional
        ``[RIG_PORT, DELAY]``; None: the command line's arguments.
    """
    import signal
    import sys

    rig_port, delay = (argv or sys.argv[1:])[:2]
    relay = Relay(int(rig_port), float(delay))
    print("relay", relay.port, flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    relay.close()


if __name__ == "__main__":
    main()
