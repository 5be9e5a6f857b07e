"""Figures from session results (PNG, matplotlib's Agg backend; no screen needed).

The four figures of the paper's section 4:

* ``fig5_angles.png``: desired (solid) vs actual (dotted) angles, and the angle errors, of the
  last trial (the first trial's error faint for comparison);
* ``fig6_position_convergence.png``: peak and RMS position error per trial;
* ``fig7_velocity_errors.png``: angular-velocity errors of the first and last trial;
* ``fig8_velocity_convergence.png``: peak and RMS velocity error per trial;

and ``energy.png``: the composite energy W_k of eq. 6-7 per trial.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

JOINT_NAMES = ("joint 1 (upper limb)", "joint 2 (forearm)")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _per_trial(iterations, key):
    return np.array([it["k"] for it in iterations]), np.array([it[key] for it in iterations])


def session_figures(result, out_dir) -> list[Path]:
    plt = _plt()
    out = Path(out_dir)
    traj = result.trajectory
    t = traj.t
    done = [tr for tr in result.trials if tr.completed]
    paths: list[Path] = []
    if not done:
        return paths
    first, last = done[0], done[-1]
    k_last = len(done)

    fig, ax = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for j in range(2):
        ax[0, j].plot(t, np.degrees(traj.q[:, j]), "k-", label="desired")
        ax[0, j].plot(t, np.degrees(last.q[:, j]), "r:", lw=2, label=f"actual, trial {k_last}")
        ax[0, j].set_title(JOINT_NAMES[j])
        ax[0, j].set_ylabel("angle (deg)")
        ax[1, j].plot(t, np.degrees(traj.q[:, j] - first.q[:, j]), color="0.7", label="trial 1")
        ax[1, j].plot(t, np.degrees(traj.q[:, j] - last.q[:, j]), "r-", label=f"trial {k_last}")
        ax[1, j].set_ylabel("angle error (deg)")
        ax[1, j].set_xlabel("time (s)")
        ax[0, j].legend(loc="upper right", fontsize=8)
        ax[1, j].legend(loc="upper right", fontsize=8)
    fig.suptitle("Figure 5: desired vs actual angles and angle errors")
    paths.append(_save(fig, out / "fig5_angles.png"))

    for key_max, key_rms, unit_label, name, title in (
        ("max_error", "rms_error", "position error (deg)", "fig6_position_convergence.png", "Figure 6: convergence of position tracking"),
        (None, "rms_velocity_error", "velocity error (deg/s)", "fig8_velocity_convergence.png", "Figure 8: convergence of velocity tracking"),
    ):
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        k, rms = _per_trial(result.iterations, key_rms)
        mk = ("o-", "s--") if len(k) <= 30 else ("-", "--")
        for j in range(2):
            if key_max:
                _, mx = _per_trial(result.iterations, key_max)
                ax[j].semilogy(k, np.degrees(mx[:, j]), mk[0], label="max |e|")
            else:
                mx_v = [np.max(np.abs(traj.qd[:, j] - tr.qd[:, j])) for tr in done]
                ax[j].semilogy(k, np.degrees(mx_v), mk[0], label="max |e'|")
            ax[j].semilogy(k, np.degrees(rms[:, j]), mk[1], label="RMS")
            ax[j].set_title(JOINT_NAMES[j])
            ax[j].set_xlabel("trial k")
            ax[j].set_ylabel(unit_label)
            ax[j].grid(True, which="both", alpha=0.3)
            ax[j].legend(fontsize=8)
        fig.suptitle(title)
        paths.append(_save(fig, out / name))

    fig, ax = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
    for j in range(2):
        ax[j].plot(t, np.degrees(traj.qd[:, j] - first.qd[:, j]), color="0.7", label="trial 1")
        ax[j].plot(t, np.degrees(traj.qd[:, j] - last.qd[:, j]), "b-", label=f"trial {k_last}")
        ax[j].set_title(JOINT_NAMES[j])
        ax[j].set_xlabel("time (s)")
        ax[j].set_ylabel("velocity error (deg/s)")
        ax[j].legend(fontsize=8)
    fig.suptitle("Figure 7: angular velocity errors")
    paths.append(_save(fig, out / "fig7_velocity_errors.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    k, w = _per_trial(result.iterations, "energy")
    ax.semilogy(k, w, "o-" if len(k) <= 30 else "-")
    ax.set_xlabel("trial k")
    ax.set_ylabel("W_k (eq. 6-7)")
    ax.set_title("Composite energy per trial")
    ax.grid(True, which="both", alpha=0.3)
    paths.append(_save(fig, out / "energy.png"))
    return paths


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def comparison_figure(curves: dict, path, title: str) -> Path:
    """RMS position error per trial for several labelled runs: ``{label: iterations}``."""
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for label, iterations in curves.items():
        if not iterations:
            continue
        k, rms = _per_trial(iterations, "rms_error")
        for j in range(2):
            ax[j].semilogy(k, np.degrees(rms[:, j]), label=label)
    for j in range(2):
        ax[j].set_title(JOINT_NAMES[j])
        ax[j].set_xlabel("trial k")
        ax[j].set_ylabel("true RMS position error (deg)")
        ax[j].grid(True, which="both", alpha=0.3)
        ax[j].axhline(0.2, color="k", ls=":", lw=1)
    ax[0].legend(fontsize=8)
    fig.suptitle(title)
    return _save(fig, Path(path))
