"""Figures from session results: matplotlib :class:`~matplotlib.figure.Figure` objects made
without pyplot (no global state, no backend chosen for the caller; nothing needs a screen),
shown in a notebook as they are or written as PNG.

The four figures of the paper's section 4:

* ``fig5_angles.png``: desired (solid) vs actual (dotted) angles, and the angle errors, of the
  last trial (the first trial's error faint for comparison);
* ``fig6_position_convergence.png``: peak and RMS position error per trial;
* ``fig7_velocity_errors.png``: angular-velocity errors of the first and last trial;
* ``fig8_velocity_convergence.png``: peak and RMS velocity error per trial;

and ``energy.png``: the composite energy W_k of eq. 6-7 per trial; with a patient
``fig11_contact_force.png`` (Figure 11), ``impedance_residual.png``, and with muscles
``pressures.png``. :func:`figure_names` lists those a result has, :func:`make_figure` makes
one (what ``SessionResult.plot`` returns), :func:`session_figures` and
:func:`interaction_figures` write them (what ``rehab-ilc simulate`` does).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from ..io.config import Config
    from ..trajectories import Trajectory


class Results(Protocol):
    """What the figures read of a session's results (a
    :class:`~rehab_ilc.simulation.result.SessionResult` is one): the configuration, the
    desired trajectory, the per-trial metrics (one dict per trial, ``k`` 1-based) and the kept
    trials' logs (each with ``k``, ``completed`` and its time series, SI units)."""

    @property
    def config(self) -> Config: ...
    @property
    def trajectory(self) -> Trajectory: ...
    @property
    def iterations(self) -> list[dict]: ...
    @property
    def trials(self) -> list: ...


JOINT_NAMES = ("joint 1 (upper limb)", "joint 2 (forearm)")


def _figure(nrows=1, ncols=1, figsize=(10, 4), margins=None, **kw):
    """A new Figure and its axes, with fixed margins (tight_layout measured every tick label
    and took half the time of a run)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    ax = fig.subplots(nrows, ncols, **kw)
    fig.subplots_adjust(
        **{"left": 0.08, "right": 0.98, "bottom": 0.12, "top": 0.84, "wspace": 0.28, "hspace": 0.35, **(margins or {})}
    )
    return fig, ax


def _envelope(t, y, max_points: int = 3000):
    """At most ``max_points`` points with the same look: per bin its min and max, so that
    chattering at the control rate stays visible (plain striding would alias it away)."""
    n = len(t)
    if n <= max_points:
        return t, y
    bins = max_points // 2
    width = n // bins
    offsets = np.arange(bins) * width
    block = y[: bins * width].reshape(bins, width)
    idx = np.sort(np.stack([offsets + block.argmin(axis=1), offsets + block.argmax(axis=1)], axis=1), axis=1).ravel()
    idx = np.concatenate([idx, np.arange(bins * width, n)])  # the tail that fills no whole bin
    return t[idx], y[idx]


def _line(ax, t, y, *args, **kwargs):
    ax.plot(*_envelope(t, y), *args, **kwargs)


def _per_trial(iterations, key):
    return np.array([it["k"] for it in iterations]), np.array([it[key] for it in iterations])


def _done(result):
    return [tr for tr in result.trials if tr.completed]


def _fig5(result):
    traj, done = result.trajectory, _done(result)
    t = traj.t
    first, last = done[0], done[-1]
    fig, ax = _figure(2, 2, figsize=(10, 6), sharex=True)
    for j in range(2):
        _line(ax[0, j], t, np.degrees(traj.q[:, j]), "k-", label="desired")
        _line(ax[0, j], t, np.degrees(last.q[:, j]), "r:", lw=2, label=f"actual, trial {last.k}")
        ax[0, j].set_title(JOINT_NAMES[j])
        ax[0, j].set_ylabel("angle (deg)")
        _line(ax[1, j], t, np.degrees(traj.q[:, j] - first.q[:, j]), color="0.7", label=f"trial {first.k}")
        _line(ax[1, j], t, np.degrees(traj.q[:, j] - last.q[:, j]), "r-", label=f"trial {last.k}")
        ax[1, j].set_ylabel("angle error (deg)")
        ax[1, j].set_xlabel("time (s)")
        ax[0, j].legend(loc="upper right", fontsize=8)
        ax[1, j].legend(loc="upper right", fontsize=8)
    fig.suptitle("Figure 5: desired vs actual angles and angle errors")
    return fig


def _convergence(result, key_max, key_rms, unit_label, title):
    traj, done = result.trajectory, _done(result)
    fig, ax = _figure(1, 2, figsize=(10, 4))
    k, rms = _per_trial(result.iterations, key_rms)
    mk = ("o-", "s--") if len(k) <= 30 else ("-", "--")
    for j in range(2):
        if key_max:
            _, mx = _per_trial(result.iterations, key_max)
            ax[j].semilogy(k, np.degrees(mx[:, j]), mk[0], label="max |e|")
        else:
            mx_v = [np.max(np.abs(traj.qd[:, j] - tr.qd[:, j])) for tr in done]
            ax[j].semilogy([tr.k for tr in done], np.degrees(mx_v), mk[0], label="max |e'| (kept trials)")
        ax[j].semilogy(k, np.degrees(rms[:, j]), mk[1], label="RMS")
        ax[j].set_title(JOINT_NAMES[j])
        ax[j].set_xlabel("trial k")
        ax[j].set_ylabel(unit_label)
        ax[j].grid(True, which="major", alpha=0.3)
        ax[j].legend(fontsize=8)
    fig.suptitle(title)
    return fig


def _fig6(result):
    return _convergence(
        result, "max_error", "rms_error", "position error (deg)", "Figure 6: convergence of position tracking"
    )


def _fig8(result):
    return _convergence(
        result, None, "rms_velocity_error", "velocity error (deg/s)", "Figure 8: convergence of velocity tracking"
    )


def _fig7(result):
    traj, done = result.trajectory, _done(result)
    t = traj.t
    first, last = done[0], done[-1]
    fig, ax = _figure(1, 2, figsize=(10, 4), sharex=True)
    for j in range(2):
        _line(ax[j], t, np.degrees(traj.qd[:, j] - first.qd[:, j]), color="0.7", label=f"trial {first.k}")
        _line(ax[j], t, np.degrees(traj.qd[:, j] - last.qd[:, j]), "b-", label=f"trial {last.k}")
        ax[j].set_title(JOINT_NAMES[j])
        ax[j].set_xlabel("time (s)")
        ax[j].set_ylabel("velocity error (deg/s)")
        ax[j].legend(fontsize=8)
    fig.suptitle("Figure 7: angular velocity errors")
    return fig


def _energy(result):
    # a narrow figure: room on the left for the y tick labels of a log axis and its label
    fig, ax = _figure(figsize=(6, 4), margins={"left": 0.16, "right": 0.96, "top": 0.9})
    k, w = _per_trial(result.iterations, "energy")
    ax.semilogy(k, w, "o-" if len(k) <= 30 else "-")
    ax.set_xlabel("trial k")
    ax.set_ylabel("W_k (eq. 6-7)")
    ax.set_title("Composite energy per trial")
    ax.grid(True, which="major", alpha=0.3)
    return fig


def _fig11(result):
    t, done = result.trajectory.t, _done(result)
    first, last = done[0], done[-1]
    fig, ax = _figure(1, 2, figsize=(10, 4), sharex=True)
    limit = result.config.safety.max_contact_force
    for a, name in enumerate("XY"):
        _line(ax[a], t, first.force[:, a], color="0.7", label=f"trial {first.k}")
        _line(ax[a], t, last.force[:, a], "b-", label=f"trial {last.k}")
        ax[a].axhline(limit, color="r", ls=":", lw=1, label="force limit")
        ax[a].axhline(-limit, color="r", ls=":", lw=1)
        ax[a].set_title(f"contact force along axis-{name}")
        ax[a].set_xlabel("time (s)")
        ax[a].set_ylabel("F (N)")
        ax[a].legend(fontsize=8)
    fig.suptitle("Figure 11: contact forces at the cuff (true)")
    return fig


def _impedance_residual(result):
    limit = result.config.safety.max_contact_force
    fig, ax = _figure(1, 2, figsize=(10, 4))
    k, res = _per_trial(result.iterations, "rms_impedance_residual")
    _, fr = _per_trial(result.iterations, "rms_contact_force")
    for j in range(2):
        ax[0].semilogy(k, res[:, j], label=JOINT_NAMES[j])
    ax[0].set_xlabel("trial k")
    ax[0].set_ylabel("RMS of M_d e'' + C_d e' + S_d e - J^T(F_d - F) (N m)")
    ax[0].set_title("target-impedance residual (eq. 4)")
    ax[0].grid(True, which="major", alpha=0.3)
    ax[0].legend(fontsize=8)
    ax[1].plot(k, fr[:, 0], label="RMS F_x")
    ax[1].plot(k, fr[:, 1], label="RMS F_y")
    _, fm = _per_trial(result.iterations, "max_contact_force_norm")
    ax[1].plot(k, fm, "r--", label="max |F|")
    ax[1].axhline(limit, color="r", ls=":", lw=1)
    ax[1].set_xlabel("trial k")
    ax[1].set_ylabel("contact force (N)")
    ax[1].set_title("contact force per trial")
    ax[1].legend(fontsize=8)
    return fig


def _pressures(result):
    t, last = result.trajectory.t, _done(result)[-1]
    fig, ax = _figure(1, 2, figsize=(10, 4), sharex=True)
    names = ("flexor", "extensor")
    for j in range(2):
        for s in range(2):
            _line(ax[j], t, last.pressure[:, 2 * j + s], label=f"{names[s]} (state)")
            _line(ax[j], t, last.pressure_cmd[:, 2 * j + s], ls=":", label=f"{names[s]} (command)")
        ax[j].set_title(f"{JOINT_NAMES[j]}, trial {last.k}")
        ax[j].set_xlabel("time (s)")
        ax[j].set_ylabel("pressure (bar)")
        ax[j].legend(fontsize=7)
    return fig


_SESSION = {
    "fig5_angles": _fig5,
    "fig6_position_convergence": _fig6,
    "fig7_velocity_errors": _fig7,
    "fig8_velocity_convergence": _fig8,
    "energy": _energy,
}
_INTERACTION = {"fig11_contact_force": _fig11, "impedance_residual": _impedance_residual}


def _builders(result) -> dict:
    """The figures ``result`` has, by name (none before a trial has completed)."""
    if not _done(result):
        return {}
    out = dict(_SESSION)
    if result.config.patient.enabled:
        out.update(_INTERACTION)
        if result.config.actuator.kind == "pam":
            out["pressures"] = _pressures
    return out


def figure_names(result: Results) -> list[str]:
    """The names of the figures :func:`make_figure` can make of ``result`` (the PNG files
    ``rehab-ilc simulate`` writes, without ``.png``).

    Parameters
    ----------
    result : Results
        A session's results (a :class:`Results`, such as a ``SessionResult``).

    Returns
    -------
    list of str
        The names, empty before a trial has completed.
    """
    return list(_builders(result))


def make_figure(result: Results, name: str) -> Figure:
    """The figure ``name`` of ``result`` as a :class:`matplotlib.figure.Figure`.

    Parameters
    ----------
    result : Results
        A session's results (a :class:`Results`, such as a
        :class:`~rehab_ilc.simulation.result.SessionResult`).
    name : str
        The figure's name, one of :func:`figure_names` (e.g. ``"fig5_angles"``).

    Returns
    -------
    matplotlib.figure.Figure
        The figure, made without pyplot.

    Raises
    ------
    ValueError
        When ``result`` has no figure ``name``; the message names the figures it has.
    """
    builders = _builders(result)
    if name not in builders:
        have = ", ".join(builders) or "none (no trial completed)"
        raise ValueError(f"figure: unknown or not available for this result: {name!r}; available: {have}")
    return builders[name](result)


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=100)
    return path


def session_figures(result: Results, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write Figures 5-8 and ``energy.png`` of ``result`` into ``out_dir``.

    Parameters
    ----------
    result : Results
        A session's results.
    out_dir : path-like
        The directory the PNG files are written into (it must exist).

    Returns
    -------
    list of pathlib.Path
        The files written; none before a trial has completed.
    """
    names = [n for n in figure_names(result) if n in _SESSION]
    return [_save(make_figure(result, n), Path(out_dir) / f"{n}.png") for n in names]


def interaction_figures(result: Results, out_dir: str | os.PathLike[str]) -> list[Path]:
    """With a patient: Figure 11 (contact force along x and y, first vs last trial), the
    impedance residual per trial, and with muscles the pressures of the last trial.

    Parameters
    ----------
    result : Results
        A session's results.
    out_dir : path-like
        The directory the PNG files are written into (it must exist).

    Returns
    -------
    list of pathlib.Path
        The files written; none without a patient or before a trial has completed.
    """
    names = [n for n in figure_names(result) if n not in _SESSION]
    return [_save(make_figure(result, n), Path(out_dir) / f"{n}.png") for n in names]


def comparison_figure(
    curves: dict[str, list[dict]], path: str | os.PathLike[str], title: str, bar_deg: float | None = None
) -> Path:
    """Several labelled runs side by side per trial, ``{label: iterations}``: true RMS position
    error of each joint (with a dotted bar at ``bar_deg``), and, when the runs have a patient, the
    RMS impedance residual (what the impedance laws are judged by) and the RMS contact force.

    Parameters
    ----------
    curves : dict
        ``{label: iterations}``: each run's per-trial metrics (one dict per trial, with ``k``
        and ``rms_error``; with ``rms_impedance_residual`` and ``rms_contact_force`` when it has
        a patient). A run without trials is left out.
    path : path-like
        The PNG file to write.
    title : str
        The figure's title.
    bar_deg : float, optional
        The tracking bar (deg), drawn as a dotted line on the position errors; None: no bar.

    Returns
    -------
    pathlib.Path
        ``path``, written.
    """
    has_force = any(its and "rms_contact_force" in its[0] for its in curves.values())
    if has_force:
        fig, grid = _figure(2, 2, figsize=(12, 7.5), margins={"top": 0.9, "bottom": 0.08, "hspace": 0.4})
        ax = list(grid.ravel())
    else:
        fig, ax = _figure(1, 2, figsize=(11, 4))
    for label, iterations in curves.items():
        if not iterations:
            continue
        k, rms = _per_trial(iterations, "rms_error")
        for j in range(2):
            ax[j].semilogy(k, np.degrees(rms[:, j]), label=label)
        if has_force:
            _, r = _per_trial(iterations, "rms_impedance_residual")
            ax[2].semilogy(k, np.hypot(r[:, 0], r[:, 1]), label=label)
            _, f = _per_trial(iterations, "rms_contact_force")
            ax[3].plot(k, np.hypot(f[:, 0], f[:, 1]), label=label)
    for j in range(2):
        ax[j].set_title(JOINT_NAMES[j])
        ax[j].set_ylabel("true RMS position error (deg)")
        if bar_deg is not None:
            ax[j].axhline(bar_deg, color="k", ls=":", lw=1)
    if has_force:
        ax[2].set_title("impedance residual (against each controller's own target)")
        ax[2].set_ylabel("RMS residual of eq. 4, |joints 1, 2| (N m)")
        ax[3].set_title("contact force")
        ax[3].set_ylabel("RMS |F| (N)")
    for a in ax:
        a.set_xlabel("trial k")
        a.grid(True, which="major", alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.suptitle(title)
    return _save(fig, Path(path))
