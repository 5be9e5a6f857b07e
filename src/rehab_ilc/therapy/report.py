"""The patient's progress report: one self-contained HTML page of their course of therapy.

``write_progress_report(record, "P001", "P001.html")`` writes a page for a therapist and a
clinical engineer that opens offline: its style is inline CSS, its figures inline PNG (drawn
on matplotlib's Agg canvas, without pyplot), and it has no script, font, stylesheet or image
to fetch. This module computes what the page shows; the page's layout and its words are the
template ``templates/progress.html.j2`` (:func:`rehab_ilc.io.html.render`), which escapes every
text that comes from the record. Angles are in degrees.
``write_progress_report(record, "P001", "P001.pdf")`` writes the same report as a PDF
(:func:`write_progress_pdf`: its tables, then the page's figures in the page's order).

The sections:

1. The patient: ID, number of sessions, dates, protocols, simulated or on the rig, the
   therapist's limits and, for a simulated patient, the simulated patient's parameters.
2. Across sessions (x = session number): an overview table; the passive range of motion per
   joint; the estimated passive stiffness per joint beside the simulated one, with the
   relative error in a table; spasticity (the simulated gain); smoothness (median SPARC and
   LDLJ); tracking error; interaction force; impedance residual (first and last exercise
   repetition); repetitions done; events per session by kind.
3. Each session: the exercise repetitions' tracking error and impedance residual against the
   repetition number (every session on one figure), and per session its phases, its
   range-of-motion moves and its events.
4. The learning carried: how each exercise block started (warm or cold, and why), session N's
   first impedance residual over session N-1's last, and the residual over the whole course.

The numbers across sessions come from :func:`progress_table` (plain data), so they can be
checked without reading HTML. "Exercise repetitions" are those of the ``exercise`` phases (the
blocks the controller learns in); the warm-up and cool-down count as repetitions done but
not in the medians. A value the record lacks (an interrupted session, a diverged repetition)
is left out of a median and shown as a dash.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..io.html import Cell
from .record import EVENT_KINDS

if TYPE_CHECKING:
    import os

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from .record import Record

__all__ = ["progress_table", "render_progress_report", "write_progress_pdf", "write_progress_report"]

DEG = 180.0 / math.pi
DPI = 100
JOINTS = ("joint 1 (shoulder)", "joint 2 (elbow)")
JOINT_COLORS = ("#1565c0", "#c62828")
GUIDED = ("warm_up", "exercise", "cool_down")
"""The phase kinds whose repetitions guide the patient's arm through the exercise."""
PHASE_LABELS = {
    "zero_force_sensor": "force sensor zeroing",
    "prom_check": "range-of-motion check",
    "warm_up": "warm-up",
    "exercise": "exercise (learning)",
    "cool_down": "cool-down",
    "rest": "rest",
}
EVENT_LABELS = {
    "force_limit_yield": "arm gave way at the force limit",
    "force_limit_stop": "arm stopped at the force limit",
    "progression": "range widened",
    "back_off": "range narrowed",
    "interrupted": "session interrupted",
}
EVENT_HELP = {
    "force_limit_yield": "the contact force neared the safety limit and the safety supervisor let the arm give way",
    "force_limit_stop": "the contact force reached the safety limit and the safety supervisor stopped the arm",
    "progression": "a block went well (small tracking error and force): the next block's range is wider",
    "back_off": "the arm gave way or stopped at the force limit in a block: the next block's range is narrower",
    "interrupted": "the session ended before its last phase (a fault or a stop); what it finished is kept",
}
# the plain meaning of the reasons the runner gives for how an exercise block started
START_REASONS = {
    ("warm", "last session"): (
        "started from what the last session learned (today's stiffness close enough to last time's)"
    ),
    ("warm", "this session"): "continued from the block before, in this session",
    ("warm", "this session, the range changed"): (
        "continued from the block before, in this session; the range was changed by progression"
    ),
}
_START = re.compile(r"^\s*(warm|cold)\b\s*(?:\((.*)\))?\s*$", re.IGNORECASE)

OVERVIEW_NOTE = (
    "Range of motion: the angles reached (from extension to flexion). Stiffness: joint 1 / joint 2. "
    "SPARC: smoothness, higher (nearer zero) is smoother. RMS error: the worse joint. "
    "Medians are over the exercise repetitions of the session."
)

# ---------------------------------------------------------------- numbers


@dataclass
class _Session:
    """A session as the record holds it: the session, its phases, repetitions and events."""

    info: dict[str, Any]
    phases: list[dict[str, Any]]
    reps: list[dict[str, Any]]
    events: list[dict[str, Any]]

    def of(self, *kinds: str) -> list[dict[str, Any]]:
        """The repetitions of the phases of ``kinds``."""
        return [r for r in self.reps if r["phase_kind"] in kinds]


def _course(record: Record, patient_id: str) -> tuple[dict[str, Any], list[_Session]]:
    patient = record.patient(patient_id)
    if patient is None:
        raise ValueError(f"patient {patient_id!r} is not in the record")
    sessions = [
        _Session(s, record.phases(s["id"]), record.repetitions(s["id"]), record.events(s["id"]))
        for s in record.sessions(patient_id)
    ]
    return patient, sessions


def _number(v: Any) -> float:
    """A stored number as a float; NaN for what is not one (JSON null stands for NaN or inf)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return math.nan
    return float(v)


def _pair(v: Any) -> list[float] | None:
    """A stored per-joint value as a list of floats (NaN where missing); None when absent."""
    if not isinstance(v, (list, tuple)) or not v:
        return None
    return [_number(x) for x in v]


def _two(v: Any) -> list[float]:
    """A stored per-joint value as exactly two floats (NaN where missing)."""
    a = (_pair(v) or [])[:2]
    return a + [math.nan] * (2 - len(a))


def _finite(values: list[float]) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    return a[np.isfinite(a)]


def _median(values: list[float]) -> float | None:
    a = _finite(values)
    return float(np.median(a)) if a.size else None


def _max(values: list[float]) -> float | None:
    a = _finite(values)
    return float(np.max(a)) if a.size else None


def _worse(v: Any) -> float:
    """The worse joint's value of a per-joint metric (its larger finite entry), NaN if none."""
    a = _finite(_pair(v) or [])
    return float(np.max(a)) if a.size else math.nan


def _deg(v: list[float] | None) -> list[float] | None:
    return None if v is None else [x * DEG for x in v]


def _start(text: Any, first_time: bool) -> tuple[str, str]:
    """How a block started: ``("warm" | "cold" | "", why)`` in plain words."""
    if not isinstance(text, str) or not text.strip():
        return "", "not recorded"
    m = _START.match(text)
    if m is None:
        return "", text
    how, reason = m.group(1).lower(), (m.group(2) or "").strip()
    if (how, reason) in START_REASONS:
        return how, START_REASONS[how, reason]
    if reason:
        return how, reason
    if how == "warm":
        return how, "started from a learned state"
    if first_time:
        return how, "nothing learned for this exercise yet"
    return how, "nothing learned to start from (the protocol does not carry learning, or the exercise is new)"


def _blocks(s: _Session, first_time: bool) -> list[dict[str, Any]]:
    """The session's exercise blocks: name, how each started, its range and residuals."""
    out: list[dict[str, Any]] = []
    for p in s.phases:
        if p["kind"] != "exercise":
            continue
        summary = p.get("summary") or {}
        reps = [r for r in s.reps if r["phase_id"] == p["id"]]
        residuals = [_worse(r["metrics"].get("rms_impedance_residual")) for r in reps]
        finite = [x for x in residuals if math.isfinite(x)]
        how, why = _start(summary.get("start"), first_time and not out)
        out.append(
            {
                "name": p["name"],
                "start": summary.get("start"),
                "warm": how == "warm" if how else None,
                "why": why,
                "range_fraction": _number(summary.get("range_fraction")) if "range_fraction" in summary else None,
                "repetitions": len(reps),
                "first_residual": finite[0] if finite else None,
                "last_residual": finite[-1] if finite else None,
            }
        )
    return out


def measured_stretch(s: _Session, key: str) -> Any:
    """``key`` of the session's stretch test (its summary, or its phase's), None without one.

    Parameters
    ----------
    s : _Session
        The session as the record holds it: its row, phases, repetitions and events.
    key : str
        A value the stretch test writes (``"spasticity_gain"``, ``"spasticity_threshold"``).

    Returns
    -------
    Any
        The session summary's ``key`` when it is set, else the first ``stretch_test`` phase
        summary's; None when neither has it.
    """
    v = (s.info.get("summary") or {}).get(key)
    if v is not None:
        return v
    return next((p["summary"].get(key) for p in s.phases if p["kind"] == "stretch_test" and p.get("summary")), None)


def _session_row(s: _Session, before: dict[str, Any] | None, first_time: bool) -> dict[str, Any]:
    info = s.info
    summary = info.get("summary") or {}
    config = info.get("config") or {}
    # the calibration as the range-of-motion phase wrote it: also there for a session cut short
    prom: dict[str, Any] = next((p["summary"] for p in s.phases if p["kind"] == "prom_check" and p.get("summary")), {})

    def measured(key: str) -> Any:
        v = summary.get(key)
        return v if v is not None else prom.get(key)

    simulated = bool(info.get("simulated"))
    day = (config.get("patient") or {}) if simulated else {}
    sim_k = summary.get("simulated_stiffness")
    sim_k = _pair(sim_k if sim_k is not None else day.get("stiffness")) if simulated else None
    sim_s = summary.get("simulated_spasticity_gain")
    sim_s = sim_s if sim_s is not None else day.get("spasticity_gain")
    stiffness = _pair(measured("stiffness"))
    rel = None
    if stiffness is not None and sim_k is not None:
        rel = [(e - t) / t if t else math.nan for e, t in zip(stiffness, sim_k, strict=False)]

    exercise = s.of("exercise")
    metrics = [r["metrics"] for r in exercise]
    rms = np.array([_two(m.get("rms_error")) for m in metrics], dtype=float).reshape(-1, 2)
    rms_joint = [_median(list(rms[:, j])) for j in range(2)]
    joint_values = [v for v in rms_joint if v is not None]
    rms_joint_deg = [math.nan if v is None else v * DEG for v in rms_joint]
    residuals = [x for x in (_worse(m.get("rms_impedance_residual")) for m in metrics) if math.isfinite(x)]
    peak = [_number(m.get("peak_force")) for m in metrics]
    first = residuals[0] if residuals else None
    last_before = before.get("last_residual") if before is not None else None
    kinds = Counter(e["kind"] for e in s.events)
    safety = config.get("safety") or {}
    return {
        "number": int(info["number"]),
        "session_id": info["id"],
        "date": info["started_at"],
        "status": info["status"],
        "protocol": info["protocol"],
        "simulated": simulated,
        "prom_min_deg": _deg(_pair(measured("prom_min"))),
        "prom_max_deg": _deg(_pair(measured("prom_max"))),
        "limit_min_deg": _deg(_pair(safety.get("joint_min"))),
        "limit_max_deg": _deg(_pair(safety.get("joint_max"))),
        "force_limit": _number(safety["max_contact_force"]) if "max_contact_force" in safety else None,
        "stiffness": stiffness,
        "damping": _pair(measured("damping")),
        "stiffness_simulated": sim_k,
        "stiffness_rel_error": rel,
        "spasticity_gain_simulated": _number(sim_s) if simulated and sim_s is not None else None,
        # the spastic catch the fast stretches found, per joint (N m s/rad; None without a stretch test)
        "spasticity_gain_j1": _two(measured_stretch(s, "spasticity_gain"))[0],
        "spasticity_gain_j2": _two(measured_stretch(s, "spasticity_gain"))[1],
        # the velocity-dependent resistance each exercise repetition measured, per joint (N m s/rad)
        "resistance_index_j1": _median([_number(_two(m.get("spasticity_index"))[0]) for m in metrics]),
        "resistance_index_j2": _median([_number(_two(m.get("spasticity_index"))[1]) for m in metrics]),
        "sparc_median": _median([_number(m.get("sparc")) for m in metrics]),
        "ldlj_median": _median([_number(m.get("ldlj")) for m in metrics]),
        "rms_error_median_deg": max(joint_values) * DEG if joint_values else None,
        "rms_error_median_joint_deg": rms_joint_deg,
        "peak_force_median": _median(peak),
        "peak_force_max": _max(peak),
        "first_residual": first,
        "last_residual": residuals[-1] if residuals else None,
        "carry_ratio": first / last_before if first is not None and last_before else None,
        "repetitions": len(s.of(*GUIDED)),
        "exercise_repetitions": len(exercise),
        "events": len(s.events),
        "events_by_kind": dict(kinds),
        "range_fraction": _number(summary["range_fraction"]) if "range_fraction" in summary else None,
        "blocks": _blocks(s, first_time),
    }


def _rows(sessions: list[_Session]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    seen_exercise = False
    for s in sessions:
        rows.append(_session_row(s, rows[-1] if rows else None, not seen_exercise))
        seen_exercise = seen_exercise or any(p["kind"] == "exercise" for p in s.phases)
    return rows


def progress_table(record: Record, patient_id: str) -> list[dict[str, Any]]:
    """The per-session numbers of the progress report, one dict per session by number.

    Parameters
    ----------
    record : Record
        The patient record.
    patient_id : str
        The patient.

    Returns
    -------
    list of dict
        Per session: ``number``, ``session_id``, ``date`` (when it started, UTC datetime),
        ``status``, ``protocol``, ``simulated``;
        ``prom_min_deg``, ``prom_max_deg``: the passive range of motion measured, per joint (deg);
        ``limit_min_deg``, ``limit_max_deg``, ``force_limit``: the therapist's limits (deg, N);
        ``stiffness``, ``damping``: the estimated passive stiffness (N m/rad) and damping
        (N m s/rad) per joint; ``stiffness_simulated``: the simulated patient's (None on a rig);
        ``stiffness_rel_error``: ``(estimated - simulated) / simulated`` per joint;
        ``spasticity_gain_simulated`` (N m s/rad, None on a rig);
        ``sparc_median``, ``ldlj_median``: the median smoothness of the exercise repetitions;
        ``rms_error_median_deg``: the median RMS tracking error of the exercise repetitions of
        the worse joint (deg), ``rms_error_median_joint_deg`` of each joint;
        ``peak_force_median``, ``peak_force_max``: of the repetitions' peak contact force (N);
        ``first_residual``, ``last_residual``: the RMS impedance residual (worse joint, N m) of
        the first and the last exercise repetition; ``carry_ratio``: this session's first
        residual over the last residual of the patient's session before it; ``repetitions`` (warm-up, exercise and
        cool-down), ``exercise_repetitions``; ``events`` (how many), ``events_by_kind``;
        ``range_fraction``: the range the next session starts from (of the range of motion);
        ``blocks``: the exercise blocks (``name``, ``start``, ``warm``, ``why``,
        ``range_fraction``, ``repetitions``, ``first_residual``, ``last_residual``).
        A per-joint value is a list of two floats (NaN where the record has none); a value the
        record does not have at all is None.

    Raises
    ------
    ValueError
        The patient is not in the record.
    """
    _, sessions = _course(record, patient_id)
    return _rows(sessions)


# ---------------------------------------------------------------- figures


def _figure(ncols: int = 1, figsize: tuple[float, float] = (9.0, 3.0), **kw: Any) -> tuple[Figure, list[Axes]]:
    from ..io.html import agg_figure

    fig = agg_figure(figsize, DPI, layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False, **kw)
    return fig, list(axes[0])


def _sessions_x(ax: Axes, label: bool = True) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if label:
        ax.set_xlabel("session")
    ax.grid(True, alpha=0.3)


def _series(rows: list[dict[str, Any]], key: str, j: int | None = None) -> np.ndarray:
    """A column of the table as floats (NaN where missing): ``rows[i][key]`` or its joint ``j``."""
    out = []
    for r in rows:
        v = r.get(key)
        if j is not None:
            v = v[j] if isinstance(v, list) and len(v) > j else None
        out.append(math.nan if v is None else float(v))
    return np.asarray(out, dtype=float)


def _log_y(ax: Axes, values: list[np.ndarray]) -> None:
    """A log y axis when every value is positive (a residual falls by decades), its ticks
    labelled as plain numbers (0.5, 1, 2, 10) rather than powers of ten."""
    from matplotlib.ticker import FuncFormatter

    vals = _finite(list(np.concatenate(values))) if values else np.array([])
    if not vals.size or np.any(vals <= 0):
        return
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))

    def minor(v: float, _: Any) -> str:
        # only the twos and fives between the decades: every minor tick would crowd the axis
        mantissa = v / 10 ** math.floor(math.log10(v) + 1e-9)
        return f"{v:g}" if round(mantissa) in (2, 5) and abs(mantissa - round(mantissa)) < 1e-6 else ""

    ax.yaxis.set_minor_formatter(FuncFormatter(minor))
    ax.tick_params(axis="y", which="minor", labelsize=7)


def _marker(n: int) -> str | None:
    return "o" if n <= 40 else None


def _prom_figure(rows: list[dict[str, Any]]) -> Figure:
    x = _series(rows, "number")
    fig, axes = _figure(2, sharex=True)
    for j, ax in enumerate(axes):
        lo, hi = _series(rows, "prom_min_deg", j), _series(rows, "prom_max_deg", j)
        c = JOINT_COLORS[j]
        ax.fill_between(x, lo, hi, color=c, alpha=0.2, lw=0, label="passive range of motion")
        ax.plot(x, lo, "-", color=c, marker=_marker(len(x)), ms=3)
        ax.plot(x, hi, "-", color=c, marker=_marker(len(x)), ms=3)
        lim_lo, lim_hi = _series(rows, "limit_min_deg", j), _series(rows, "limit_max_deg", j)
        if np.isfinite(lim_lo).any():
            ax.plot(x, lim_lo, "--", color="#757575", lw=1, label="therapist's limits")
            ax.plot(x, lim_hi, "--", color="#757575", lw=1)
        ax.set_title(JOINTS[j], fontsize=10)
        ax.set_ylabel("angle (deg)")
        _sessions_x(ax)
        ax.legend(fontsize=8, loc="best")
    return fig


def _stiffness_figure(rows: list[dict[str, Any]]) -> Figure:
    x = _series(rows, "number")
    fig, axes = _figure(2, sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(x, _series(rows, "stiffness", j), "-", marker="o", ms=4, color=JOINT_COLORS[j], label="estimated")
        sim = _series(rows, "stiffness_simulated", j)
        if np.isfinite(sim).any():
            ax.plot(x, sim, "--", marker="s", ms=4, color="#757575", label="simulated patient")
        ax.set_title(JOINTS[j], fontsize=10)
        ax.set_ylabel("stiffness (N m/rad)")
        _sessions_x(ax)
        ax.legend(fontsize=8, loc="best")
    return fig


def _line_figure(
    rows: list[dict[str, Any]], lines: list[tuple[str, str, str]], ylabel: str, log: bool = False
) -> Figure:
    """One panel of columns against the session: ``lines`` of ``(key, label, style)``."""
    x = _series(rows, "number")
    fig, [ax] = _figure(1, figsize=(9.0, 3.0))
    for key, label, style in lines:
        ax.plot(x, _series(rows, key), style, marker=_marker(len(x)), ms=4, label=label)
    if log:
        _log_y(ax, [_series(rows, key) for key, _, _ in lines])
    ax.set_ylabel(ylabel)
    _sessions_x(ax)
    if len(lines) > 1:
        ax.legend(fontsize=8, loc="best")
    return fig


def _smoothness_figure(rows: list[dict[str, Any]]) -> Figure:
    x = _series(rows, "number")
    fig, axes = _figure(2, sharex=True)
    for ax, key, title in zip(axes, ("sparc_median", "ldlj_median"), ("SPARC", "LDLJ"), strict=True):
        ax.plot(x, _series(rows, key), "-", marker=_marker(len(x)), ms=4, color="#6a1b9a")
        ax.set_title(f"{title} (median of the exercise repetitions)", fontsize=10)
        ax.set_ylabel(f"{title} (higher = smoother)")
        _sessions_x(ax)
    return fig


def _tracking_figure(rows: list[dict[str, Any]]) -> Figure:
    x = _series(rows, "number")
    fig, [ax] = _figure(1)
    ax.plot(x, _series(rows, "rms_error_median_deg"), "-", marker=_marker(len(x)), ms=4, color="k", label="worse joint")
    for j in range(2):
        y = _series(rows, "rms_error_median_joint_deg", j)
        ax.plot(x, y, ":", color=JOINT_COLORS[j], lw=1.2, label=JOINTS[j])
    ax.set_ylabel("RMS tracking error (deg)")
    ax.set_ylim(bottom=0)
    _sessions_x(ax)
    ax.legend(fontsize=8, loc="best")
    return fig


def _force_figure(rows: list[dict[str, Any]]) -> Figure:
    x = _series(rows, "number")
    fig, [ax] = _figure(1)
    ax.plot(x, _series(rows, "peak_force_median"), "-", marker=_marker(len(x)), ms=4, label="median peak force")
    ax.plot(x, _series(rows, "peak_force_max"), "-", marker=_marker(len(x)), ms=4, label="largest peak force")
    limit = _series(rows, "force_limit")
    if np.isfinite(limit).any():
        ax.plot(x, limit, "--", color="#c62828", lw=1, label="safety limit")
    ax.set_ylabel("contact force (N)")
    ax.set_ylim(bottom=0)
    _sessions_x(ax)
    ax.legend(fontsize=8, loc="best")
    return fig


def _repetitions_figure(rows: list[dict[str, Any]]) -> Figure:
    x = _series(rows, "number")
    ex = _series(rows, "exercise_repetitions")
    other = _series(rows, "repetitions") - ex
    fig, [ax] = _figure(1, figsize=(9.0, 2.6))
    ax.bar(x, ex, color="#1565c0", label="exercise (learning)")
    ax.bar(x, other, bottom=ex, color="#90caf9", label="warm-up and cool-down")
    ax.set_ylabel("repetitions")
    _sessions_x(ax)
    ax.legend(fontsize=8, loc="best")
    return fig


def _per_repetition(s: _Session) -> tuple[np.ndarray, np.ndarray]:
    """The session's exercise repetitions: RMS tracking error (worse joint, deg) and impedance
    residual (worse joint, N m), in the order they ran."""
    metrics = [r["metrics"] for r in s.of("exercise")]
    err = np.array([_worse(m.get("rms_error")) * DEG for m in metrics], dtype=float)
    res = np.array([_worse(m.get("rms_impedance_residual")) for m in metrics], dtype=float)
    return err, res


def _repetition_figure(sessions: list[_Session]) -> Figure:
    """Every session's exercise repetitions on one figure per quantity, coloured by session."""
    from matplotlib import colormaps
    from matplotlib.colors import Normalize

    fig, axes = _figure(2, figsize=(10.0, 3.4))
    numbers = [int(s.info["number"]) for s in sessions]
    norm = Normalize(min(numbers), max(max(numbers), min(numbers) + 1))
    cmap = colormaps["viridis"]
    positive = []
    for s, n in zip(sessions, numbers, strict=True):
        err, res = _per_repetition(s)
        if not len(err):
            continue
        k = np.arange(1, len(err) + 1)
        color = cmap(norm(n))
        label = f"session {n}" if len(sessions) <= 8 else None
        axes[0].plot(k, err, "-", color=color, lw=1.2, label=label)
        axes[1].plot(k, res, "-", color=color, lw=1.2, label=label)
        positive.append(res)
    axes[0].set_ylabel("RMS tracking error (deg)")
    axes[0].set_ylim(bottom=0)
    axes[1].set_ylabel("impedance residual (N m)")
    _log_y(axes[1], positive)
    for ax in axes:
        ax.set_xlabel("exercise repetition in the session")
        _sessions_x(ax, label=False)
    if len(sessions) <= 8:
        axes[1].legend(fontsize=7, loc="best")
    else:
        from matplotlib.cm import ScalarMappable
        from matplotlib.ticker import MaxNLocator

        mappable = ScalarMappable(norm=norm, cmap=cmap)
        fig.colorbar(mappable, ax=axes, label="session", shrink=0.9, ticks=MaxNLocator(integer=True))
    return fig


def _course_figure(sessions: list[_Session], rows: list[dict[str, Any]]) -> Figure:
    """The impedance residual of every exercise repetition of the course in order, the session
    boundaries marked, each block's first repetition marked warm or cold."""
    fig, [ax] = _figure(1, figsize=(10.0, 3.2))
    offset = 0
    ticks, labels = [], []
    warm_x: list[float] = []
    warm_y: list[float] = []
    cold_x: list[float] = []
    cold_y: list[float] = []
    values = []
    for s, row in zip(sessions, rows, strict=True):
        _, res = _per_repetition(s)
        k = offset + np.arange(1, len(res) + 1)
        ax.plot(k, res, "-", color="#37474f", lw=1)
        values.append(res)
        # the first repetition of each block: where it started from
        at = 0
        for block in row["blocks"]:
            if at < len(res) and block["warm"] is not None:
                (warm_x if block["warm"] else cold_x).append(float(k[at]))
                (warm_y if block["warm"] else cold_y).append(float(res[at]))
            at += block["repetitions"]
        if len(res):
            ticks.append(offset + 0.5 * (len(res) + 1))
            labels.append(str(row["number"]))
        offset += len(res)
        ax.axvline(offset + 0.5, color="#b0bec5", lw=0.8)
    ax.plot(warm_x, warm_y, "o", color="#2e7d32", ms=5, label="block started warm")
    ax.plot(cold_x, cold_y, "s", color="#1565c0", ms=5, label="block started cold")
    _log_y(ax, values)
    # at most about 20 session labels: more would overlap
    step = max(1, math.ceil(len(ticks) / 20))
    ax.set_xticks(ticks[::step], labels[::step])
    ax.set_xlabel("session (its exercise repetitions in order)")
    ax.set_ylabel("impedance residual (N m)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return fig


# ---------------------------------------------------------------- the page's values


DASH = "\u2013"
"""What a table shows for a value the record does not have."""


def _f(v: Any, digits: int = 2) -> str:
    """A number for a table; a dash for one the record does not have."""
    if v is None or isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return DASH
    return f"{v:.{digits}f}"


def _pct(v: Any, digits: int = 0, sign: bool = False) -> str:
    if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
        return DASH
    return f"{100 * v:{'+' if sign else ''}.{digits}f} %"


def _j(v: Any, j: int) -> Any:
    return v[j] if isinstance(v, list) and len(v) > j else None


def _date(d: Any, time: bool = True) -> str:
    if not isinstance(d, datetime):
        return DASH
    return d.strftime("%Y-%m-%d %H:%M UTC" if time else "%Y-%m-%d")


def _text(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v, ensure_ascii=False)


def _facts(patient: dict[str, Any], rows: list[dict[str, Any]]) -> list[list[str]]:
    """The patient's facts as (label, value) rows."""
    facts: list[list[str]] = [["Patient ID", str(patient["id"])]]
    statuses = Counter(r["status"] for r in rows)
    status = ", ".join(f"{n} {k}" for k, n in statuses.items())
    facts.append(["Sessions", f"{len(rows)}" + (f" ({status})" if rows else "")])
    if rows:
        facts.append(["Dates", f"{_date(rows[0]['date'])} to {_date(rows[-1]['date'])}"])
        protocols = list(dict.fromkeys(r["protocol"] for r in rows))
        facts.append(["Protocol" + ("s" if len(protocols) > 1 else ""), ", ".join(protocols)])
        sim = [r["number"] for r in rows if r["simulated"]]
        if len(sim) == len(rows):
            where = "simulation: a simulated patient's arm, not a person"
        elif not sim:
            where = "the rehabilitation robot (rig)"
        else:
            where = f"both: sessions {', '.join(str(n) for n in sim)} in simulation, the others on the rig"
        facts.append(["Run on", where])
        last = rows[-1]
        limits = []
        if last["force_limit"] is not None:
            limits.append(f"contact force up to {_f(last['force_limit'], 0)} N")
        for j in range(2):
            lo, hi = _j(last["limit_min_deg"], j), _j(last["limit_max_deg"], j)
            if lo is not None and hi is not None:
                limits.append(f"{JOINTS[j]} from {_f(lo, 0)}\u00b0 to {_f(hi, 0)}\u00b0")
        if limits:
            facts.append(["Therapist's limits (latest session)", "; ".join(limits)])
    facts.append(["Patient added to the record", _date(patient.get("created_at"))])
    return facts


def _simulated_rows(p: dict[str, Any]) -> list[list[str]]:
    """The simulated patient's parameters as (what, value) rows."""
    known = {"stiffness", "spasticity_gain", "spasticity_threshold", "voluntary_amplitude", "rate", "noise", "seed"}
    rows = []
    k = _pair(p.get("stiffness"))
    if k is not None:
        per_joint = "; ".join(f"{JOINTS[j]}: {_f(_j(k, j), 2)}" for j in range(min(2, len(k))))
        rows.append(["passive stiffness on the first day (N m/rad)", per_joint])
    if "spasticity_gain" in p:
        what = (
            "spasticity gain on the first day (N m s/rad): extra resistance per rad/s of stretch speed "
            "above the threshold"
        )
        rows.append([what, _f(_number(p["spasticity_gain"]), 2)])
    if "spasticity_threshold" in p:
        v = _number(p["spasticity_threshold"])
        rows.append(["spasticity threshold (stretch speed)", f"{_f(v, 2)} rad/s ({_f(v * DEG, 0)}\u00b0/s)"])
    a = _pair(p.get("voluntary_amplitude"))
    if a is not None:
        per_joint = "; ".join(f"{JOINTS[j]}: {_f(_j(a, j), 2)}" for j in range(min(2, len(a))))
        rows.append(["the patient's own effort, amplitude per joint (N m; 0: fully passive)", per_joint])
    if "rate" in p:
        rows.append(["daily fall of stiffness and spasticity", _pct(_number(p["rate"]), 1)])
    if "noise" in p:
        rows.append(["day-to-day random variation (standard deviation)", _pct(_number(p["noise"]), 1)])
    if "seed" in p:
        rows.append(["random seed", str(p["seed"])])
    rows.extend([key, _text(v)] for key, v in p.items() if key not in known)
    return rows


def _overview_cells(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The overview table: its ``head`` and ``body``."""
    head = [
        "Session",
        "Date",
        "Status",
        f"Range of motion, {JOINTS[0]} (deg)",
        f"Range of motion, {JOINTS[1]} (deg)",
        "Stiffness est. (N m/rad)",
        "SPARC",
        "RMS error (deg)",
        "Peak force, median (N)",
        "Impedance residual first \u2192 last (N m)",
        "Repetitions",
        "Events",
    ]
    body = []
    for r in rows:
        prom = [
            f"{_f(_j(r['prom_min_deg'], j), 0)} to {_f(_j(r['prom_max_deg'], j), 0)}"
            if r["prom_min_deg"] is not None and r["prom_max_deg"] is not None
            else DASH
            for j in range(2)
        ]
        k = r["stiffness"]
        body.append(
            [
                str(r["number"]),
                _date(r["date"], time=False),
                r["status"],
                *prom,
                " / ".join(_f(_j(k, j), 2) for j in range(2)) if k is not None else DASH,
                _f(r["sparc_median"], 2),
                _f(r["rms_error_median_deg"], 2),
                _f(r["peak_force_median"], 1),
                f"{_f(r['first_residual'], 2)} \u2192 {_f(r['last_residual'], 2)}",
                str(r["repetitions"]),
                str(r["events"]),
            ]
        )
    return {"head": head, "body": body}


def _stiffness_cells(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The stiffness table: its ``head`` and ``body``, and whether it has a ``simulated`` truth."""
    head = ["Session"]
    for name in JOINTS:
        head += [f"{name}: estimated", "simulated", "relative error"]
    body = []
    for r in rows:
        cells = [str(r["number"])]
        for j in range(2):
            cells += [
                _f(_j(r["stiffness"], j), 2),
                _f(_j(r["stiffness_simulated"], j), 2),
                _pct(_j(r["stiffness_rel_error"], j), 1, sign=True),
            ]
        body.append(cells)
    simulated = any(r["stiffness_simulated"] is not None for r in rows)
    return {"head": head, "body": body, "simulated": simulated}


def _events_cells(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The events per session by kind: ``head``, ``body`` and the kinds' ``help``."""
    kinds = list(EVENT_KINDS) + sorted({k for r in rows for k in r["events_by_kind"]} - set(EVENT_KINDS))
    head = ["Session", *(EVENT_LABELS.get(k, k) for k in kinds), "All"]
    body = [[str(r["number"]), *(str(r["events_by_kind"].get(k, 0)) for k in kinds), str(r["events"])] for r in rows]
    help_ = [(EVENT_LABELS.get(k, k), EVENT_HELP[k]) for k in kinds if k in EVENT_HELP]
    return {"head": head, "body": body, "help": help_}


_NOT_LEARNING = {"warm_up": "does not learn", "cool_down": "does not learn"}


def _phase_cells(s: _Session) -> list[list[Any]]:
    """A session's phases: number, name, kind, repetitions, how it started, its range."""
    counts = Counter(r["phase_id"] for r in s.reps)
    body: list[list[Any]] = []
    for p in s.phases:
        summary = p.get("summary") or {}
        how = _start(summary.get("start"), False)[0] if p["kind"] == "exercise" else ""
        frac = summary.get("range_fraction")
        nxt = summary.get("next_range_fraction")
        state = "" if p.get("ended_at") is not None else " (not finished)"
        body.append(
            [
                str(p["index"] + 1),
                p["name"] + state,
                PHASE_LABELS.get(p["kind"], p["kind"]),
                str(counts.get(p["id"], 0)),
                Cell(how, how) if how else _NOT_LEARNING.get(p["kind"], DASH),
                _pct(_number(frac)) if frac is not None else DASH,
                _pct(_number(nxt)) if nxt is not None else DASH,
            ]
        )
    return body


def _prom_move_cells(s: _Session) -> list[list[str]]:
    """A session's range-of-motion moves: joint, direction, angle reached, what stopped it."""
    body = []
    for r in s.of("prom_check"):
        m = r["metrics"]
        joint = m.get("joint")
        name = JOINTS[joint - 1] if isinstance(joint, int) and 1 <= joint <= 2 else _text(joint)
        stopped = m.get("stopped_by_force")
        by = "force threshold" if stopped else "therapist's limit" if stopped is not None else DASH
        reached = _f(_number(m.get("reached")) * DEG, 1)
        body.append([name, str(m.get("direction", "")), reached, by, _f(_number(m.get("peak_force")), 1)])
    return body


SHOWN_EVENTS = 50
"""A session's events listed on the page (one that hit the force limit every sample would bury it)."""


def _event_cells(s: _Session) -> list[list[str]]:
    """A session's first :data:`SHOWN_EVENTS` events: time, phase, what, detail."""
    names = {p["id"]: p["name"] for p in s.phases}
    body = []
    for e in s.events[:SHOWN_EVENTS]:
        detail = e.get("detail") or {}
        if e["kind"] in ("progression", "back_off") and {"from", "to"} <= set(detail):
            text = f"range {_pct(_number(detail['from']))} \u2192 {_pct(_number(detail['to']))}"
        else:
            text = _text({k: v for k, v in detail.items() if k != "event"})
        what = EVENT_LABELS.get(e["kind"], e["kind"])
        body.append([_f(_number(e.get("time")), 2), names.get(e.get("phase_id"), ""), what, text])
    return body


def _session_view(s: _Session, r: dict[str, Any]) -> dict[str, Any]:
    """One session's part of section 3: its title, phases, moves and events."""
    title = (
        f"Session {r['number']}: {_date(r['date'])}, {r['protocol']}, {r['status']}, "
        f"{r['repetitions']} repetitions, {r['events']} events"
    )
    more = max(0, len(s.events) - SHOWN_EVENTS)
    return {
        "title": title,
        "phases": _phase_cells(s),
        "moves": _prom_move_cells(s),
        "events": _event_cells(s),
        "more": more,
    }


def _carried_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Section 4's table: per session its blocks (how each started, why, its residuals) and
    the ratio of its first residual to the last session's last."""
    out = []
    for r in rows:
        blocks = [
            {
                "name": b["name"],
                "how": "warm" if b["warm"] else "cold" if b["warm"] is not None else "",
                "why": b["why"],
                "residuals": f"{_f(b['first_residual'], 2)} \u2192 {_f(b['last_residual'], 2)}",
            }
            for b in r["blocks"]
        ]
        out.append({"number": r["number"], "blocks": blocks, "ratio": _f(r["carry_ratio"], 2)})
    return out


def _spasticity_lines(rows: list[dict[str, Any]]) -> list[tuple[str, str, str]]:
    """The spasticity figure's lines (key, label, style); empty when no session has a value."""
    lines = [
        ("spasticity_gain_j1", "fast stretches: spastic catch, joint 1", "-"),
        ("spasticity_gain_j2", "fast stretches: spastic catch, joint 2", "-"),
        ("resistance_index_j1", "exercise: velocity-dependent resistance, joint 1", ":"),
        ("resistance_index_j2", "exercise: velocity-dependent resistance, joint 2", ":"),
    ]
    if any(r["spasticity_gain_simulated"] is not None for r in rows):
        lines.append(("spasticity_gain_simulated", "simulated spasticity gain", "--"))
    return lines if any(r[key] is not None for r in rows for key, _, _ in lines) else []


def _figures(sessions: list[_Session], rows: list[dict[str, Any]]) -> list[tuple[str, str, Callable[[], Figure]]]:
    """The report's figures in the page's order: (name in the template, caption, drawing).

    The HTML page places each by its name; the PDF draws them one per page in this order."""
    figures: list[tuple[str, str, Callable[[], Figure]]] = [
        ("prom", "passive range of motion per joint across sessions", lambda: _prom_figure(rows)),
        ("stiffness", "estimated passive stiffness per joint across sessions", lambda: _stiffness_figure(rows)),
    ]
    lines = _spasticity_lines(rows)
    if lines:
        figures.append(
            (
                "spasticity",
                "velocity-dependent resistance across sessions",
                lambda: _line_figure(rows, lines, "N m s/rad"),
            )
        )
    residuals = [
        ("first_residual", "first exercise repetition", "-"),
        ("last_residual", "last exercise repetition", "-"),
    ]
    figures += [
        ("smoothness", "median SPARC and LDLJ across sessions", lambda: _smoothness_figure(rows)),
        ("tracking", "median RMS tracking error across sessions", lambda: _tracking_figure(rows)),
        ("force", "median and largest peak contact force across sessions", lambda: _force_figure(rows)),
        (
            "residual",
            "impedance residual of the first and last exercise repetition across sessions",
            lambda: _line_figure(rows, residuals, "impedance residual (N m)", log=True),
        ),
        ("repetitions", "repetitions per session", lambda: _repetitions_figure(rows)),
    ]
    if any(len(s.of("exercise")) for s in sessions):
        figures += [
            (
                "per_repetition",
                "RMS tracking error and impedance residual per repetition",
                lambda: _repetition_figure(sessions),
            ),
            ("course", "impedance residual over the whole course", lambda: _course_figure(sessions, rows)),
        ]
    return figures


def _notes(patient: dict[str, Any]) -> tuple[dict[str, Any] | None, list[list[str]]]:
    """The patient's notes: the simulated patient's parameters (None for a person), and the
    other notes as (key, text) rows."""
    notes = dict(patient.get("notes") or {})
    simulated = notes.pop("simulated", None)
    return (simulated if isinstance(simulated, dict) else None), [[k, _text(v)] for k, v in notes.items()]


def render_progress_report(record: Record, patient_id: str) -> str:
    """The patient's progress report as one self-contained HTML document.

    Parameters
    ----------
    record : Record
        The patient record.
    patient_id : str
        The patient.

    Returns
    -------
    str
        The HTML (the template ``therapy/templates/progress.html.j2``): inline CSS, inline PNG
        figures, no script and nothing fetched.

    Raises
    ------
    ValueError
        The patient is not in the record.
    """
    from ..io.html import figure_img, render

    patient, sessions = _course(record, patient_id)
    rows = _rows(sessions)
    simulated, notes = _notes(patient)
    figures = {name: figure_img(draw(), alt, DPI) for name, alt, draw in (_figures(sessions, rows) if rows else [])}
    return render(
        "rehab_ilc.therapy",
        "progress.html.j2",
        title=f"Progress report: patient {patient_id}",
        facts=_facts(patient, rows),
        simulated=_simulated_rows(simulated) if simulated is not None else None,
        notes=notes,
        sessions=[_session_view(s, r) for s, r in zip(sessions, rows, strict=True)],
        overview=_overview_cells(rows),
        overview_note=OVERVIEW_NOTE,
        stiffness=_stiffness_cells(rows),
        spasticity_simulated=any(r["spasticity_gain_simulated"] is not None for r in rows),
        events=_events_cells(rows),
        carried=_carried_rows(rows),
        figures=figures,
        dash=DASH,
    )


REPORT_SUFFIXES = (".html", ".htm", ".pdf")
"""The suffixes of the files a progress report is written as."""


def write_progress_report(record: Record, patient_id: str, out_path: str | os.PathLike[str]) -> Path:
    """Write the patient's progress report to ``out_path``: a PDF (:func:`write_progress_pdf`)
    when its name ends in ``.pdf``, the HTML page (:func:`render_progress_report`) when it ends
    in ``.html`` or ``.htm``.

    Parameters
    ----------
    record : Record
        The patient record.
    patient_id : str
        The patient.
    out_path : str or os.PathLike
        The file to write (its directory must exist). Written beside and renamed into place:
        an existing file is replaced whole or, on a failure, left as it was.

    Returns
    -------
    pathlib.Path
        The file written.

    Raises
    ------
    ValueError
        The patient is not in the record, or the file's suffix is neither of these.
    """
    path = Path(out_path)
    if path.suffix.lower() not in REPORT_SUFFIXES:
        raise ValueError(f"{path.name}: a report is FILE.html or FILE.pdf, not {path.suffix or 'no suffix'}")
    if path.suffix.lower() == ".pdf":
        return write_progress_pdf(record, patient_id, path)
    from ..io.outdir import write_text_atomic

    write_text_atomic(path, render_progress_report(record, patient_id))
    return path


# ---------------------------------------------------------------- PDF

A4_LANDSCAPE = (11.69, 8.27)  # in
ROWS_PER_PAGE = 18  # sessions per page of the overview table


def _text_page(title: str) -> Figure:
    from ..io.html import agg_figure

    fig = agg_figure(A4_LANDSCAPE, DPI)
    fig.text(0.05, 0.95, title, fontsize=15, weight="bold", va="top")
    return fig


def _table_page(fig: Figure, head: list[str], body: list[list[Any]], top: float, font: float = 7.5) -> None:
    """A table of the page's cells drawn on ``fig`` from ``top`` (figure fraction) down."""
    import textwrap

    ax = fig.add_axes((0.05, 0.05, 0.9, top - 0.05))
    ax.axis("off")
    cells = [[textwrap.fill(str(c), 38) for c in row] for row in body]
    labels = [textwrap.fill(h, 14) for h in head] if head else None
    table = ax.table(cellText=cells, colLabels=labels, loc="upper left", cellLoc="left")
    table.auto_set_font_size(False)
    table.set_fontsize(font)
    table.auto_set_column_width(list(range(len(cells[0]) if cells else 0)))
    cellmap = table.get_celld()
    lines: dict[int, int] = {}  # a row is as tall as its tallest cell
    for (r, _), cell in cellmap.items():
        lines[r] = max(lines.get(r, 1), cell.get_text().get_text().count("\n") + 1)
    for (r, _), cell in cellmap.items():
        cell.set_edgecolor("#cfd8dc")
        cell.set_height(0.021 * (lines[r] + 0.4) * font / 7.5)
        if head and r == 0:
            cell.set_facecolor("#eceff1")


def write_progress_pdf(record: Record, patient_id: str, out_path: str | os.PathLike[str]) -> Path:
    """Write the patient's progress report as a PDF (A4 landscape) to ``out_path``: the
    patient's facts, the overview table and the per-session stiffness table, then every
    figure of the HTML page (:func:`render_progress_report`), in its order, one per page
    with its caption as the title. Drawn with matplotlib's PDF backend (no pyplot); the
    document's title is "Progress report: patient ID".

    Parameters
    ----------
    record : Record
        The patient record.
    patient_id : str
        The patient.
    out_path : str or os.PathLike
        The PDF to write (its directory must exist); written beside and renamed into place.

    Returns
    -------
    pathlib.Path
        The file written.

    Raises
    ------
    ValueError
        The patient is not in the record.
    """
    from matplotlib.backends.backend_pdf import PdfPages

    from ..io.outdir import atomic_file

    patient, sessions = _course(record, patient_id)
    rows = _rows(sessions)
    title = f"Progress report: patient {patient_id}"

    path = Path(out_path)
    with atomic_file(path) as tmp:
        meta = {"Title": title, "Subject": "progress across therapy sessions", "Creator": "rehab_ilc"}
        with PdfPages(tmp, metadata=meta) as pdf:

            def page(fig: Figure) -> None:
                try:
                    pdf.savefig(fig)
                finally:
                    fig.clear()

            fig = _text_page(title)
            simulated, notes = _notes(patient)
            facts = _facts(patient, rows)
            if simulated is not None:
                facts += [["Simulated patient: " + k, v] for k, v in _simulated_rows(simulated)]
            facts += [["Note: " + k, v] for k, v in notes]  # as the page's notes
            _table_page(fig, [], facts, 0.88, font=9)
            page(fig)
            if not rows:
                page(_text_page("No sessions are recorded for this patient yet."))
                return path
            overview = _overview_cells(rows)
            for start in range(0, len(overview["body"]), ROWS_PER_PAGE):
                fig = _text_page("Across sessions" + (" (continued)" if start else ""))
                _table_page(fig, overview["head"], overview["body"][start : start + ROWS_PER_PAGE], 0.9)
                fig.text(0.05, 0.03, OVERVIEW_NOTE, fontsize=8, color="#546e7a", wrap=True)
                page(fig)
            stiffness = _stiffness_cells(rows)
            for start in range(0, len(stiffness["body"]), ROWS_PER_PAGE):
                fig = _text_page("Passive stiffness per session (N m/rad)")
                _table_page(fig, stiffness["head"], stiffness["body"][start : start + ROWS_PER_PAGE], 0.9, font=9)
                page(fig)
            # the HTML page's figures, in its order, one per page with its caption as the title
            for _, caption, draw in _figures(sessions, rows):
                fig = draw()
                fig.suptitle(caption[:1].upper() + caption[1:], fontsize=11)
                page(fig)
    return path
