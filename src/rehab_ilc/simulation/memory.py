"""How much memory a session's time series take, checked before any of them is allocated.

A session holds arrays of one row per sample (``N + 1 = round(trajectory.duration /
simulation.dt) + 1`` rows) and a few float64 columns each; :func:`session_memory` counts them
(an estimate from above, of what is held at once), and :func:`check_memory` refuses a session,
or a chunk of a batch, that would need more than ``simulation.max_memory`` bytes: by default
:data:`RAM_FRACTION` of this machine's RAM, so that a typo in ``simulation.dt`` or
``trajectory.duration`` is a one-line error instead of a machine that swaps or a process the
kernel kills. :class:`~rehab_ilc.simulation.member.Member` checks every session it sets up
(:func:`~rehab_ilc.simulation.session.simulate`, ``rehab-ilc compare``, the real-time loop),
:func:`~rehab_ilc.simulation.batch.simulate_batch` each chunk of members held at once.
"""

from __future__ import annotations

import os

# the default budget: this fraction of the machine's RAM (the rest for the interpreter, the
# compiled kernels, writing results.nc, and the other processes of the machine)
RAM_FRACTION = 0.5

_BYTES = 8  # float64

# columns per sample of one TrialLog (its buffers, simulation/result.py), without theta's m:
# x (12), qdd, tau_cmd, tau, force, force_meas (2 each), pressure_cmd (4), q_meas, qd_meas,
# e_meas, ed_meas (2 each), yielded (1), u_ff (2)
_TRIAL_COLUMNS = 12 + 5 * 2 + 4 + 4 * 2 + 1 + 2
# per session besides its trials, without theta's: the exercise on its grid (t, q_d, q_d',
# q_d'': 7; F_d, the repeating disturbance, the limb's voluntary torque: 6), the learning state
# (u_ff, its next and its raw update: 6), a trial's random inputs (angle, velocity, force noise,
# disturbance, a zero block, the non-repeating draw: 12) and what a batch stacks of all those
# for its kernels (20)
_SESSION_COLUMNS = 7 + 6 + 6 + 12 + 20
# theta's columns per session besides the trials': theta_ref, theta_prev, its next and raw
# update, and the batch's stacks of theta_ref and theta_prev
_SESSION_THETA = 6


def ram_bytes() -> int | None:
    """This machine's physical memory in bytes (``os.sysconf``), None where it cannot be read.

    Returns
    -------
    int or None
        The physical memory (bytes), or None where ``os.sysconf`` cannot report it.
    """
    try:
        pages, size = os.sysconf("SC_PHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None
    return pages * size if pages > 0 and size > 0 else None


def memory_budget(cfg) -> int | None:
    """``simulation.max_memory``, or :data:`RAM_FRACTION` of the RAM if unset.

    Parameters
    ----------
    cfg : Config
        The validated configuration.

    Returns
    -------
    int or None
        The memory budget (bytes); None (no limit) when ``simulation.max_memory`` is unset and
        the RAM cannot be read.
    """
    if cfg.simulation.max_memory is not None:
        return int(cfg.simulation.max_memory)
    ram = ram_bytes()
    return None if ram is None else int(RAM_FRACTION * ram)


def kept_trials(keep, iterations: int) -> int:
    """How many trials ``simulation.keep_trials`` keeps the full time series of (without the
    one a divergence keeps); :func:`~rehab_ilc.simulation.result.keep_trial` in closed form.

    Parameters
    ----------
    keep : str or int
        ``simulation.keep_trials``: ``"all"``, ``"none"``, ``"ends"`` (the first and the last
        trial) or an integer j (every j-th trial, plus the first and the last).
    iterations : int
        The number of trials of the session (``simulation.iterations``).

    Returns
    -------
    int
        The number of trials kept.
    """
    if keep == "all":
        return iterations
    if keep == "none":
        return 0
    if keep == "ends":
        return min(iterations, 2)
    j = int(keep)  # every j-th, plus the first and the last
    return iterations // j + (j > 1) + (iterations % j != 0 and iterations > 1)


def _samples(cfg) -> int:
    return int(round(cfg.trajectory.duration / cfg.simulation.dt)) + 1


def session_memory(cfg, sessions: int = 1) -> int:
    """Bytes of time series ``sessions`` sessions like ``cfg`` hold at once (an estimate from above).

    Per session: the trial that runs, each kept trial (``simulation.keep_trials``, plus one
    for a trial that diverges) with the copy ``results.nc`` is written from, and the
    exercise, learning state and random inputs of :data:`_SESSION_COLUMNS`.

    Parameters
    ----------
    cfg : Config
        The validated configuration every session is like.
    sessions : int, optional
        How many such sessions are held at once.

    Returns
    -------
    int
        The estimate (bytes).
    """
    from ..control.laws import n_theta

    sim = cfg.simulation
    m = n_theta(cfg.controller.regressor)
    trial = _TRIAL_COLUMNS + m
    # what results.nc stacks of each kept trial: q, qd, qdd, e, ed, e_meas, ed_meas, tau_cmd, tau,
    # u_ff (2 each), theta; with a patient q_h, force, force_meas (2 each) and yielded; with
    # muscles pressure and pressure_cmd (4 each)
    written = 20 + m + (7 if cfg.patient.enabled else 0) + (8 if cfg.actuator.kind == "pam" else 0)
    kept = kept_trials(sim.keep_trials, sim.iterations) + 1
    columns = trial + _SESSION_COLUMNS + _SESSION_THETA * m + kept * (trial + written)
    return _BYTES * _samples(cfg) * columns * int(sessions)


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000:
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return f"{n:.3g} TB"


def check_memory(cfg, sessions: int = 1) -> int:
    """Raise :class:`~rehab_ilc.io.config.ConfigError` if ``sessions`` sessions like ``cfg``
    need more than :func:`memory_budget`; return the estimate otherwise.

    Parameters
    ----------
    cfg : Config
        The validated configuration every session is like.
    sessions : int, optional
        How many such sessions are held at once (a batch's chunk of members).

    Returns
    -------
    int
        The estimate (bytes), :func:`session_memory`'s.

    Raises
    ------
    ConfigError
        The estimate is above the budget. The message is one line: the estimate, the budget,
        and the settings that set them.
    """
    need = session_memory(cfg, sessions)
    budget = memory_budget(cfg)
    if budget is None or need <= budget:
        return need
    from ..io.config import ConfigError

    sim = cfg.simulation
    of = (
        f"{_size(budget)}, {RAM_FRACTION:g} of this machine's RAM"
        if sim.max_memory is None
        else f"{_size(budget)}, simulation.max_memory"
    )
    who = "a session" if sessions == 1 else f"{sessions} sessions held at once (a batch chunk)"
    smaller = "" if sessions == 1 else ", or pass a smaller chunk"
    raise ConfigError(
        f"simulation.max_memory: {who} must fit in the memory budget ({of}; set simulation.max_memory in bytes "
        f"to change it), got an estimate of {_size(need)}: {_samples(cfg):.4g} samples per trial "
        f"(trajectory.duration = {cfg.trajectory.duration:g} s / simulation.dt = {sim.dt:g} s), "
        f"{kept_trials(sim.keep_trials, sim.iterations)} of simulation.iterations = {sim.iterations} trials kept "
        f"(simulation.keep_trials = {sim.keep_trials!r}); raise simulation.dt, shorten trajectory.duration, "
        f"keep fewer trials or run fewer simulation.iterations{smaller}"
    )
