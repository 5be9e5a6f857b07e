"""Studies: several sessions of the same task, compared.

:func:`ablation` answers "what does each robust variant of eq. 5 buy?": it runs the
``robust`` preset with every variant on, then with each one switched off in turn, and the
faithful law both at the paper's 0.1 ms and at 1 ms, all for the same number of trials.
``rehab-ilc ablation --out DIR`` writes ``ablation.json``, ``ablation.md`` and ``ablation.png``.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

# label -> (preset, --set overrides, --unset keys, what it shows)
ABLATION_VARIANTS = {
    "robust (all variants)": ("robust", [], [], "sat + projection + forgetting + Q-filter"),
    "robust, sgn instead of sat": ("robust", ["controller.switching=sign"], [], "faithful switching"),
    "robust, no projection": ("robust", ["controller.projection=false"], [], "theta unbounded"),
    "robust, no forgetting": ("robust", ["controller.forgetting=0.0"], [], "lambda = 0"),
    "robust, no Q-filter": ("robust", [], ["controller.q_filter_cutoff"], "theta learned at every frequency"),
    "faithful, 0.1 ms, no noise": ("paper", [], [], "the paper's setting, run past 5 trials"),
    "faithful, 1 ms, noise": (
        "robust",
        [
            "controller.switching=sign",
            "controller.projection=false",
            "controller.forgetting=0.0",
            "controller.gamma=15.0",
            "simulation.stability_check=warn",
        ],
        ["controller.q_filter_cutoff"],
        "eq. 5 as printed, on a real valve loop",
    ),
}


def _row(label, what, result) -> dict:
    rms = np.degrees(np.array([it["rms_error"] for it in result.iterations])) if result.iterations else np.zeros((0, 2))
    row = {
        "variant": label,
        "what": what,
        "trials_completed": len(result.iterations),
        "diverged_at": result.diverged_at,
    }

    def at(k):
        return rms[k - 1].round(4).tolist() if len(rms) >= k else None

    row["rms_deg_trial_5"] = at(5)
    row["rms_deg_trial_50"] = at(50)
    row["rms_deg_last"] = rms[-1].round(4).tolist() if len(rms) else None
    row["best_rms_deg"] = rms.min(axis=0).round(4).tolist() if len(rms) else None
    row["max_rms_deg_from_50"] = rms[49:].max(axis=0).round(4).tolist() if len(rms) >= 50 else None
    if len(rms):
        row["worst_ratio_to_best_so_far"] = float((rms / np.minimum.accumulate(rms, axis=0)).max().round(3))
    else:
        row["worst_ratio_to_best_so_far"] = None
    row["iterations"] = result.iterations
    return row


def ablation_configs(iterations: int = 200) -> dict:
    """The validated config of every variant of :data:`ABLATION_VARIANTS`, by label.

    Parameters
    ----------
    iterations : int, optional
        Trials per session (``simulation.iterations``), the same for every variant.

    Returns
    -------
    dict of str to Config
        Label -> validated config.
    """
    from ..io.config import load_config

    return {
        label: load_config(preset=preset, overrides=[*overrides, f"simulation.iterations={iterations}"], unset=unset)
        for label, (preset, overrides, unset, _what) in ABLATION_VARIANTS.items()
    }


def ablation(iterations: int = 200, progress: Callable[[str], None] | None = None) -> list[dict]:
    """Run every variant of :data:`ABLATION_VARIANTS` for ``iterations`` trials (each checked
    against the memory budget before the first one runs).

    Parameters
    ----------
    iterations : int, optional
        Trials per variant.
    progress : callable, optional
        ``progress(label)`` after each variant has run.

    Returns
    -------
    list of dict
        One row per variant, in the order of :data:`ABLATION_VARIANTS`: ``variant``, ``what``,
        ``trials_completed``, ``diverged_at``, the RMS position errors (deg, per joint) at
        trials 5 and 50 (``rms_deg_trial_5``, ``rms_deg_trial_50``), at the last trial
        (``rms_deg_last``), their best (``best_rms_deg``) and worst from trial 50
        (``max_rms_deg_from_50``), ``worst_ratio_to_best_so_far`` and the per-trial metrics
        (``iterations``); None where a variant has too few trials.

    Raises
    ------
    ~rehab_ilc.io.config.ConfigError
        A variant needs more memory than the budget (:func:`~rehab_ilc.simulation.memory.check_memory`).
    """
    from ..simulation.memory import check_memory
    from ..simulation.session import simulate

    configs = ablation_configs(iterations)
    for cfg in configs.values():
        check_memory(cfg)
    rows = []
    for label, cfg in configs.items():
        what = ABLATION_VARIANTS[label][3]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            result = simulate(cfg)
        rows.append(_row(label, what, result))
        if progress:
            progress(label)
    return rows


def write_ablation(rows: list[dict], out_dir: str | os.PathLike[str]) -> Path:
    """Write the rows of :func:`ablation` into ``out_dir`` as ``ablation.json``, ``ablation.md``
    (RMS position errors in deg) and ``ablation.png``.

    Parameters
    ----------
    rows : list of dict
        The rows of :func:`ablation`.
    out_dir : path-like
        The directory, made when missing.

    Returns
    -------
    pathlib.Path
        ``out_dir``.
    """
    from ..analysis.figures import comparison_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation.json").write_text(json.dumps(rows, indent=2))
    lines = [
        "| variant | RMS e (deg) trial 5 | trial 50 | last | worst from 50 | worst / best-so-far | stopped |",
        "|---|---|---|---|---|---|---|",
    ]
    fmt = lambda v: "-" if v is None else " / ".join(f"{x:.3f}" for x in v)
    for r in rows:
        d = r["diverged_at"]
        stop = "-" if d is None else f"trial {d['trial']}, t = {d['time']:.3f} s, joint {d['joint']}"
        ratio = "-" if r["worst_ratio_to_best_so_far"] is None else f"{r['worst_ratio_to_best_so_far']:.2f}"
        lines.append(
            f"| {r['variant']} | {fmt(r['rms_deg_trial_5'])} | {fmt(r['rms_deg_trial_50'])} | "
            f"{fmt(r['rms_deg_last'])} | {fmt(r['max_rms_deg_from_50'])} | {ratio} | {stop} |"
        )
    (out / "ablation.md").write_text("\n".join(lines) + "\n")
    comparison_figure(
        {r["variant"]: r["iterations"] for r in rows},
        out / "ablation.png",
        "Adaptive ILC over many trials: faithful eq. 5 vs its robust variants",
        bar_deg=0.2,
    )
    return out


def compare(
    preset: str | None,
    controllers: list[str],
    config_path: str | Path | None = None,
    overrides: list[str] | None = None,
    progress: Callable[[str], None] | None = None,
    unset: list[str] | None = None,
) -> list[dict]:
    """The same scenario under each controller kind: one row per controller.

    Each run is the resolved scenario with ``controller.kind`` replaced; everything else
    (arm, patient, noise seed, gains, impedance target) stays the same. Every config is
    resolved, and checked against the memory budget, before the first run.

    Parameters
    ----------
    preset : str or None
        The preset the scenario starts from.
    controllers : list of str
        The controller kinds (``controller.kind``), one run each.
    config_path : path-like, optional
        A config file merged over the preset.
    overrides : list of str, optional
        ``dotted.key=value`` items applied over the file.
    progress : callable, optional
        ``progress(kind)`` after each run.
    unset : list of str, optional
        Dotted keys put back to their defaults (:func:`~rehab_ilc.io.config.load_config`).

    Returns
    -------
    list of dict
        One row per controller: ``controller``, ``trials_completed``, ``diverged_at``,
        ``events`` (their count), ``iterations`` (the per-trial metrics) and, when a trial ran,
        ``rms_error_deg_first`` and ``rms_error_deg_last`` (deg, per joint); with a contact
        force, ``rms_contact_force_last`` (N, per axis), ``max_contact_force_all`` (N, over
        every trial), ``rms_impedance_residual_first`` and ``rms_impedance_residual_last`` (N m).

    Raises
    ------
    ~rehab_ilc.io.config.ConfigError
        A config does not resolve, or needs more memory than the budget.
    """
    from ..io.config import load_config
    from ..simulation.memory import check_memory
    from ..simulation.session import simulate

    configs = [
        load_config(config_path, preset, [*(overrides or []), f"controller.kind={kind}"], unset=unset)
        for kind in controllers
    ]
    for cfg in configs:
        check_memory(cfg)
    rows = []
    for kind, cfg in zip(controllers, configs, strict=False):
        result = simulate(cfg)
        it = result.iterations
        row = {
            "controller": kind,
            "trials_completed": len(it),
            "diverged_at": result.diverged_at,
            "events": len(result.events),
            "iterations": it,
        }
        if it:
            last = it[-1]
            row["rms_error_deg_first"] = np.degrees(it[0]["rms_error"]).round(4).tolist()
            row["rms_error_deg_last"] = np.degrees(last["rms_error"]).round(4).tolist()
            if "rms_contact_force" in last:
                row["rms_contact_force_last"] = np.round(last["rms_contact_force"], 3).tolist()
                row["max_contact_force_all"] = round(max(i["max_contact_force_norm"] for i in it), 3)
                row["rms_impedance_residual_first"] = np.round(it[0]["rms_impedance_residual"], 3).tolist()
                row["rms_impedance_residual_last"] = np.round(last["rms_impedance_residual"], 3).tolist()
        rows.append(row)
        if progress:
            progress(kind)
    return rows


def write_compare(rows: list[dict], out_dir: str | os.PathLike[str], title: str) -> Path:
    """Write the rows of :func:`compare` into ``out_dir`` as ``compare.json``, ``compare.md``
    (RMS errors in deg, forces in N, residuals in N m) and ``compare.png``.

    Parameters
    ----------
    rows : list of dict
        The rows of :func:`compare`.
    out_dir : path-like
        The directory, made when missing.
    title : str
        The figure's title.

    Returns
    -------
    pathlib.Path
        ``out_dir``.
    """

    def stopped(r):
        d = r["diverged_at"]
        return "-" if d is None else f"trial {d['trial']}, t = {d['time']:.3f} s"

    columns = [
        ("controller", lambda r: r["controller"]),
        ("RMS e (deg) trial 1", lambda r: _fmt(r.get("rms_error_deg_first"))),
        ("last trial", lambda r: _fmt(r.get("rms_error_deg_last"))),
        ("RMS F x / y (N), last", lambda r: _fmt(r.get("rms_contact_force_last"))),
        ("max \\|F\\| (N), all", lambda r: _fmt(r.get("max_contact_force_all"))),
        ("impedance residual (N m), trial 1", lambda r: _fmt(r.get("rms_impedance_residual_first"))),
        ("last", lambda r: _fmt(r.get("rms_impedance_residual_last"))),
        ("stopped", stopped),
    ]
    return _write_comparison(rows, out_dir, "compare", "controller", columns, title)


def _fmt(v) -> str:
    """A table cell: a number or a pair (``a / b``) to 3 decimals, ``-`` for none."""
    return "-" if v is None else (" / ".join(f"{x:.3f}" for x in v) if isinstance(v, list) else f"{v:.3f}")


def _write_comparison(rows: list[dict], out_dir, name: str, label: str, columns, title: str) -> Path:
    """``NAME.json`` (the rows), ``NAME.md`` (a Markdown table: one column per ``(header,
    cell(row))`` of ``columns``) and ``NAME.png`` (:func:`~rehab_ilc.analysis.figures.comparison_figure`
    of the rows' iterations, each labelled by its ``label`` value) in ``out_dir``."""
    from ..analysis.figures import comparison_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(rows, indent=2))
    lines = ["| " + " | ".join(h for h, _ in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r) for _, cell in columns) + " |" for r in rows]
    (out / f"{name}.md").write_text("\n".join(lines) + "\n")
    comparison_figure({r[label]: r["iterations"] for r in rows}, out / f"{name}.png", title)
    return out


def compare_sensors(cfg, progress: Callable[[str], None] | None = None) -> list[dict]:
    """What IMU angles cost the learning: the session of ``cfg`` with its encoders (its own
    ``[noise]``), then with an IMU on each link (``[imu]`` on, the encoders' noise off, since the
    IMUs replace them). Both are measured on the true state, with what the patient gets beside:
    the motion delivered, the peak contact force, the trials cut.

    The encoders' session is :func:`~rehab_ilc.simulation.session.simulate`'s; the IMUs' runs
    through the real-time loop against the simulated arm
    (:func:`~rehab_ilc.realtime.loop.simulate_loop`, sample for sample the same session but for
    the angles), since Fusion runs in Python at every sample.

    Parameters
    ----------
    cfg : Config
        The validated scenario (its ``[imu]`` section as the IMUs are set; ``imu.enabled`` is set
        for the second run).
    progress : callable, optional
        ``progress(label)`` after each run.

    Returns
    -------
    list of dict
        Two rows, ``"encoders"`` then ``"IMUs"``: ``sensors``, ``seconds`` (the run's wall
        time), ``trials_completed``, ``stops`` (protective stops) and ``stop_reasons``,
        ``iterations`` (per-trial metrics, true state), and when a trial ran
        ``rms_error_deg_first`` / ``rms_error_deg_last`` (deg, per joint, true),
        ``rms_measured_error_deg_last`` (deg: the error the law saw in the last trial),
        ``rms_angle_error_deg_last`` (deg: measured minus true angle, last trial),
        ``rms_angle_deg_last`` (deg: how much the arm moved about its mean, last trial); with a
        contact force ``max_contact_force_all`` (N, over every trial).
    """
    from ..io.config import ENCODER_NOISE
    from ..realtime.loop import simulate_loop
    from ..simulation.session import simulate

    imu_cfg = cfg.replace(**{"imu.enabled": True, **{f"noise.{k}": 0.0 for k in ENCODER_NOISE}})
    runs = (("encoders", simulate, cfg.replace(**{"imu.enabled": False})), ("IMUs", simulate_loop, imu_cfg))
    rows = []
    for label, run, c in runs:
        start = time.perf_counter()
        result = run(c)
        it = result.iterations
        row: dict = {
            "sensors": label,
            "seconds": round(time.perf_counter() - start, 3),
            "trials_completed": len(it),
            "stops": sum(e.get("event") == "protective_stop" for e in result.events),
            "stop_reasons": [e.get("detail") for e in result.events if e.get("event") == "protective_stop"],
            "diverged_at": result.diverged_at,
            "iterations": it,
        }
        if it:
            row["rms_error_deg_first"] = np.degrees(it[0]["rms_error"]).round(4).tolist()
            row["rms_error_deg_last"] = np.degrees(it[-1]["rms_error"]).round(4).tolist()
            if "max_contact_force_norm" in it[-1]:
                row["max_contact_force_all"] = round(max(i["max_contact_force_norm"] for i in it), 3)
            last = next((t for t in reversed(result.trials) if t.completed), None)
            if last is not None:
                rms = lambda a: np.degrees(np.sqrt(np.nanmean(a**2, axis=0))).round(4).tolist()
                row["rms_measured_error_deg_last"] = rms(last.e_meas)
                row["rms_angle_error_deg_last"] = rms(last.q_meas - last.x[:, 0:2])
                q = last.x[:, 0:2]
                row["rms_angle_deg_last"] = rms(q - np.nanmean(q, axis=0))
        rows.append(row)
        if progress:
            progress(label)
    return rows


def write_sensors(rows: list[dict], out_dir: str | os.PathLike[str], title: str) -> Path:
    """Write the rows of :func:`compare_sensors` into ``out_dir`` as ``sensors.json``,
    ``sensors.md`` (angles in deg, forces in N) and ``sensors.png`` (true RMS error by trial).

    Parameters
    ----------
    rows : list of dict
        The rows of :func:`compare_sensors`.
    out_dir : path-like
        The directory, made when missing.
    title : str
        The figure's title.

    Returns
    -------
    pathlib.Path
        ``out_dir``.
    """
    columns = [
        ("angles from", lambda r: r["sensors"]),
        ("RMS e (deg), trial 1", lambda r: _fmt(r.get("rms_error_deg_first"))),
        ("last trial", lambda r: _fmt(r.get("rms_error_deg_last"))),
        ("RMS e the law saw, last", lambda r: _fmt(r.get("rms_measured_error_deg_last"))),
        ("angle error (deg), last", lambda r: _fmt(r.get("rms_angle_error_deg_last"))),
        ("motion delivered, RMS angle (deg), last", lambda r: _fmt(r.get("rms_angle_deg_last"))),
        ("max \\|F\\| (N), all", lambda r: _fmt(r.get("max_contact_force_all"))),
        ("trials", lambda r: str(r["trials_completed"])),
        ("stops", lambda r: str(r["stops"])),
    ]
    return _write_comparison(rows, out_dir, "sensors", "sensors", columns, title)
