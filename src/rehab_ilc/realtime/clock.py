"""The deadline wait both sides of the link use (and the benchmark's empty-loop anchor)."""

from __future__ import annotations

import time


def wait_until(deadline: float, spin: float) -> float:
    """Sleep until ``spin`` s before ``deadline`` (``time.perf_counter`` seconds), then busy-wait
    the rest: a sleep alone wakes up tens to hundreds of microseconds late. Returns the time of
    waking (at or after the deadline)."""
    while True:
        now = time.perf_counter()
        rem = deadline - now
        if rem <= 0:
            return now
        if rem > spin:
            time.sleep(rem - spin)


def empty_loop(seconds: float, dt: float, spin: float) -> dict:
    """The deadline wait with nothing to do, for ``seconds`` at period ``dt``: what this machine
    gives any loop (late wake-ups, missed deadlines, pauses). The real-time session runs it
    before it starts (``realtime.preflight``); ``benchmarks/realtime.py`` uses it as its anchor."""
    import numpy as np

    n = max(1, int(seconds / dt))
    late = np.empty(n)
    t0 = time.perf_counter() + dt
    for i in range(n):
        deadline = t0 + i * dt
        late[i] = wait_until(deadline, spin) - deadline
    late *= 1e6
    return {
        "cycles": n,
        "lateness_p99_us": float(np.percentile(late, 99)),
        "lateness_max_us": float(late.max()),
        "missed": int(np.sum(late > dt * 1e6)),
        "missed_fraction": float(np.mean(late > dt * 1e6)),
        "pauses_over_20ms": int(np.sum(late > 20e3)),
    }
