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
