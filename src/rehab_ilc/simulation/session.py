"""A session: K trials of the same exercise, learning between them.

``for k in trials: trial(plant, controller, trajectory) -> log -> metrics -> learn(log)``.
Each trial starts at the desired initial state plus the configured initial-state error.
A trial that diverges stops the session; every completed trial is kept, and the partial one
is kept too (its rows after the stop are NaN) so nothing recorded is lost. The session runs
as a batch of one (:func:`simulate`); its pieces are the builders (:mod:`.build`), the member
(:mod:`.member`) and the result (:mod:`.result`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from .member import Member

if TYPE_CHECKING:
    from ..io.config import Config
    from .result import SessionResult


def simulate(
    cfg: Config,
    progress: Callable[[int, dict | None], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> SessionResult:
    """Run the session described by a validated :class:`~rehab_ilc.io.config.Config`: a batch
    of one, through the same compiled session step as
    :func:`~rehab_ilc.simulation.batch.simulate_batch`.

    Parameters
    ----------
    cfg : Config
        The validated configuration of the session.
    progress : callable, optional
        ``progress(k, metrics)``, called after each trial (metrics None for a diverged one).
    stop : callable, optional
        ``stop()``, asked before each trial: when it returns True the session ends there, and
        the result holds the trials completed (a Ctrl-C of ``rehab-ilc simulate``).

    Returns
    -------
    SessionResult
        The session's trials, metrics and events.

    Raises
    ------
    ConfigError
        The session's time series would not fit in the memory budget
        (:func:`~rehab_ilc.simulation.memory.check_memory`), or ``controller.q_filter_edges``
        is ``"periodic"`` for a trajectory that does not end where it starts, or its angles come
        from IMUs (``imu.enabled``: run it with :func:`rehab_ilc.realtime.loop.simulate_loop`).
    StabilityError
        The gains fail the stability check and ``simulation.stability_check`` is ``"error"``.
    """
    from .batch import refuse_imu, run_members

    refuse_imu(cfg)  # before any work
    mem = Member(cfg)
    run_members([mem], progress=progress, stop=stop)
    return mem.result
