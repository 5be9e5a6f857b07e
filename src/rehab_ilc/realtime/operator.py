"""What the operator's side of a real-time session decides, whatever front end runs it (the
``rig run`` command, a script): Ctrl-C and SIGTERM as an e-stop (:func:`estop_on_signals`, on
the package's one handling of stop signals, :func:`stop_signals`), and
what the preflight's measurement of the machine means for the session's limits
(:func:`preflight_verdict`)."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..io.config import Config
    from .supervisor import Supervisor

# the preflight's share of missed deadlines above which a machine is not fit for a session
PREFLIGHT_MISSED_FRACTION = 0.005


@contextmanager
def stop_signals(handler: Callable[[int, list[int]], None]) -> Iterator[list[int]]:
    """While the block runs, SIGINT (Ctrl-C) and SIGTERM are appended to the list this yields and
    handed to ``handler``. Afterwards both are ignored, so that what the block completed is
    written whole before the program says so and exits. The one way the package's long runs
    take a stop signal: the rig's e-stop (:func:`estop_on_signals`), a therapy session's end, a
    study's or a simulation's stop.

    Parameters
    ----------
    handler : callable
        ``handler(signum, caught)`` on each signal, ``caught`` the signals so far, this one
        included (it may raise in the main thread).

    Yields
    ------
    list of int
        The signals caught, in order, appended to as they come.
    """
    caught: list[int] = []

    def on_signal(signum, _frame):
        caught.append(signum)
        handler(signum, caught)

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    try:
        yield caught
    finally:
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, signal.SIG_IGN)


def estop_on_signals(supervisor: Supervisor):
    """While the block runs (a session), SIGINT (Ctrl-C) and SIGTERM are an e-stop: the
    supervisor stops the arm (vents it) in the next cycle and the session ends, keeping every
    completed trial. Afterwards both are ignored (:func:`stop_signals`).

    Parameters
    ----------
    supervisor : Supervisor
        The session's supervisor: each signal requests its e-stop, named after the signal.

    Returns
    -------
    contextlib.AbstractContextManager
        The context manager of :func:`stop_signals`: its ``with`` yields the signals caught, in
        order (list of int).
    """
    return stop_signals(lambda signum, _caught: supervisor.request_estop(signal.Signals(signum).name))


@dataclass(frozen=True)
class PreflightVerdict:
    """What the preflight found: ``line``, the measurement in one line; ``warning``, when the
    machine missed more deadlines than a session can live with, or paused longer than the
    supervisor waits for a sample (``safety.stale_cycles``, ``safety.max_skipped_samples``),
    what to expect and how to study the loop on such a machine (None: fit)."""

    line: str
    warning: str | None


def preflight_verdict(figures: dict, cfg: Config) -> PreflightVerdict:
    """The verdict on the preflight's ``figures`` for the session ``cfg``.

    Parameters
    ----------
    figures : dict
        :func:`~rehab_ilc.realtime.clock.empty_loop`'s figures (``missed_fraction``,
        ``lateness_max_us`` are read).
    cfg : Config
        The session's configuration (``simulation.dt``, ``safety.stale_cycles``,
        ``safety.max_skipped_samples``).

    Returns
    -------
    PreflightVerdict
        The measurement in one line, and a warning (None: fit) when more than
        :data:`PREFLIGHT_MISSED_FRACTION` of the deadlines were missed or the longest pause
        exceeds what the supervisor waits for a sample.
    """
    pause_ms = figures["lateness_max_us"] / 1e3
    line = (
        f"preflight: this machine missed {100 * figures['missed_fraction']:.2f} % of {cfg.simulation.dt * 1e3:g} ms "
        f"deadlines with no work at all, longest pause {pause_ms:.1f} ms"
    )
    safety = cfg.safety
    budget = min(safety.stale_cycles, safety.max_skipped_samples) * cfg.simulation.dt
    if figures["missed_fraction"] <= PREFLIGHT_MISSED_FRACTION and pause_ms <= 1e3 * budget:
        return PreflightVerdict(line, None)
    return PreflightVerdict(
        line,
        line + f"; expect missed deadlines, and stops with these limits (safety.stale_cycles = "
        f"{safety.stale_cycles}, safety.max_skipped_samples = {safety.max_skipped_samples}, "
        f"the rig's realtime.watchdog). To study the loop on such a machine, not to run a patient: "
        f"'rig serve ... --set realtime.watchdog=0.2' and 'rig run ... --set safety.stale_cycles=200 "
        f"--set safety.max_skipped_samples=200' (docs: the real-time loop)",
    )
