"""The deadline wait both sides of the link use (and the benchmark's empty-loop anchor), and
the scheduling class a loop runs in (``realtime.priority``)."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager


class PriorityError(ValueError):
    """``realtime.priority`` cannot be had in this process; the message names the key."""


def check_priority(priority: int) -> None:
    """Refuse, in one line naming ``realtime.priority``, a real-time priority this process may
    not take: the system has no ``SCHED_FIFO``, or the process lacks the right (root,
    ``CAP_SYS_NICE`` or an ``rtprio`` limit). Tried and undone at once, before any work starts.

    Parameters
    ----------
    priority : int
        The ``SCHED_FIFO`` priority asked for (1-99); 0 (the normal scheduler) always passes.

    Raises
    ------
    PriorityError
        The priority is out of range, or this process may not take it.
    """
    if priority == 0:
        return
    with realtime_priority(priority):
        pass


def may_take_priority(priority: int) -> bool:
    """Whether this process may run under ``SCHED_FIFO`` at ``priority`` (see :func:`check_priority`).

    Parameters
    ----------
    priority : int
        The ``SCHED_FIFO`` priority (1-99), or 0 for the normal scheduler.

    Returns
    -------
    bool
        True when :func:`check_priority` passes.
    """
    try:
        check_priority(priority)
    except PriorityError:
        return False
    return True


@contextmanager
def realtime_priority(priority: int) -> Iterator[None]:
    """Run the block in the calling thread under ``SCHED_FIFO`` at ``priority`` (1-99), then
    put back the scheduling it had; 0 leaves the scheduling alone.

    Why: at the normal priority any other process of the machine, an unprivileged user's
    included, shares the CPU with the loop by the kernel's fair share, and a busy one (a flood
    of packets being sent, a build) makes the loop's cycles late. A ``SCHED_FIFO`` thread runs
    whenever it is ready, before every normal one; the loop sleeps most of each period, so the
    rest of the machine keeps the CPU the loop does not use (and the kernel's real-time
    throttling, ``/proc/sys/kernel/sched_rt_runtime_us``, keeps at least 5 % for it even so).

    Parameters
    ----------
    priority : int
        The ``SCHED_FIFO`` priority (1-99); 0 leaves the scheduling alone.

    Yields
    ------
    None
        While the block runs under that priority.

    Raises
    ------
    PriorityError
        The system has no ``SCHED_FIFO``, the priority is out of range, or this process may
        not take it.
    """
    if priority == 0:
        yield
        return
    if not hasattr(os, "sched_setscheduler"):
        raise PriorityError(f"realtime.priority: this system has no SCHED_FIFO scheduling; use 0, got {priority}")
    top = os.sched_get_priority_max(os.SCHED_FIFO)
    if not 1 <= priority <= top:
        raise PriorityError(f"realtime.priority: 0 (normal) or 1..{top} (SCHED_FIFO), got {priority}")
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as err:
        raise PriorityError(
            f"realtime.priority: this process may not run under SCHED_FIFO at {priority} ({err.strerror}): it "
            "needs root, CAP_SYS_NICE or an rtprio limit of at least that (limits.conf); or use 0"
        ) from None
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, param)


def wait_until(deadline: float, spin: float) -> float:
    """Sleep until ``spin`` s before ``deadline`` (``time.perf_counter`` seconds), then busy-wait
    the rest: a sleep alone wakes up tens to hundreds of microseconds late.

    Parameters
    ----------
    deadline : float
        When to wake (``time.perf_counter`` s).
    spin : float
        How long before the deadline the sleep ends and the busy wait begins (s).

    Returns
    -------
    float
        The time of waking (``time.perf_counter`` s, at or after the deadline).
    """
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
    before it starts (``realtime.preflight``); ``benchmarks/realtime.py`` uses it as its anchor.

    Parameters
    ----------
    seconds : float
        How long to run (s); at least one cycle.
    dt : float
        The period (s).
    spin : float
        The busy wait before each deadline (s), as :func:`wait_until` takes it.

    Returns
    -------
    dict
        ``cycles``; ``lateness_p99_us`` and ``lateness_max_us``, the wake-ups' lateness (us);
        ``missed`` and ``missed_fraction``, the wake-ups more than a period late;
        ``pauses_over_20ms``, those more than 20 ms late.
    """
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
