"""The self-contained HTML report of a study or a gain tuning.

``write_report("DIR")`` writes ``DIR/report.html``: one file that opens offline (its figures
are inline PNG, its style inline CSS; no script, font or stylesheet is fetched), for a
reviewer of the controller rather than of the code. This module computes what the page shows;
its layout and words are the templates ``templates/study.html.j2``, ``tuning.html.j2`` and
the study sections both share, ``sections.html.j2`` (:func:`rehab_ilc.io.html.render`).

- A study directory (:func:`~rehab_ilc.studies.run.run_study`): what the study is (preset,
  controller, population, varied keys, grid), the members' status, the convergence bands of
  the primary metric per grid point, the failure rates per grid point, the sensitivity of the
  final error to every varied parameter, and the chunks' log.
- A tuning directory (``DIR/tune.json``, :mod:`~rehab_ilc.studies.tune`): the objective, the
  optimisation history, the parameters' importances, the best parameters beside the base's,
  the validation of the tuned gains against the base's on the held-out population, then the
  study sections of that population with the tuned gains.

The primary metric is ``rms_impedance_residual`` (N m) when the study has it (an impedance
law), otherwise ``rms_error``; angles are shown in degrees. The numbers the report shows come
from small functions that return plain data (:func:`convergence_bands`, :func:`failure_table`,
:func:`sensitivity`, :func:`study_summary`, :func:`optimisation_history`,
:func:`validation_table`), so that they can be checked without reading HTML.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import textwrap
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..io.outdir import write_text_atomic
from .spec import StudyError, read_toml
from .store import CHUNKS, RESULTS, STUDY_FILE
from .tune import STORAGE, STUDY_NAME

if TYPE_CHECKING:
    import xarray as xr
    from matplotlib.figure import Figure

REPORT = "report.html"
TUNE_FILE = "tune.json"
# the statuses in the order a reader takes them in: finished, then the ways a member fails
STATUS_ORDER = ("ok", "force_stop", "diverged", "refused", "pending")
STATUS_COLORS = {
    "ok": "#2e7d32",
    "force_stop": "#ef6c00",
    "diverged": "#c62828",
    "refused": "#757575",
    "pending": "#cfd8dc",
}
# the members whose trials the bands summarise: those that ran to the end (a force stop cuts a
# trial short but the member goes on learning)
COMPLETED = ("ok", "force_stop")
METRIC_NAMES = {
    "rms_error": "RMS position error",
    "max_error": "peak position error",
    "rms_velocity_error": "RMS velocity error",
    "rms_impedance_residual": "RMS impedance residual",
    "max_contact_force": "peak contact force",
    "rms_contact_force": "RMS contact force",
    "max_contact_force_norm": "peak contact force magnitude",
    "energy": "composite energy",
}
DPI = 110
# a figure of more panel rows than this is unreadable; the tables still hold every grid point
MAX_BAND_ROWS = 24
STATISTICS = {"p90": "90th percentile", "p50": "median", "mean": "mean", "max": "maximum"}

# ---------------------------------------------------------------- reading a study directory


def open_results(out: str | os.PathLike[str]) -> xr.Dataset:
    """``DIR/results.zarr`` of a study, read without Dask (a report reads each array once).

    Parameters
    ----------
    out : path-like
        The study directory ``DIR``.

    Returns
    -------
    xarray.Dataset
        The study's store, lazily opened with ``chunks=None`` (numpy arrays, no Dask).

    Raises
    ------
    StudyError
        ``DIR`` holds no ``results.zarr`` (no chunk of a study has finished there).
    """
    import xarray as xr

    path = Path(out) / RESULTS
    if not path.exists():
        raise StudyError(f"DIR: {out} holds no {RESULTS} (no chunk of a study has finished there)")
    return xr.open_zarr(path, chunks=None)


def _json_attr(ds: xr.Dataset, name: str, default: Any = None) -> Any:
    try:
        return json.loads(ds.attrs[name])
    except (KeyError, TypeError, ValueError):
        return default


def primary_metric(ds: xr.Dataset) -> str | None:
    """``rms_impedance_residual`` for a law that controls the impedance (the one a tuning of it
    minimises by default), otherwise ``rms_error``.

    A tracking law that carries a patient also has the residual, but its job is the trajectory.

    Parameters
    ----------
    ds : xarray.Dataset
        A study's ``results.zarr`` (:func:`open_results`); its ``base_config`` attribute names
        the controller law.

    Returns
    -------
    str or None
        The metric's name; ``rms_error`` for an impedance law whose store has no residual;
        ``None`` when no member has run a trial, so that no metric was laid out.
    """
    from ..control.registry import LAWS

    kind = (_json_attr(ds, "base_config", {}) or {}).get("controller", {}).get("kind")
    law = LAWS.get(kind) if kind else None
    impedance = law is not None and law.reference is not None
    for name in ("rms_impedance_residual", "rms_error") if impedance else ("rms_error",):
        if name in ds.data_vars:
            return name
    return None


def unit_scale(units: str | None) -> tuple[float, str]:
    """The factor from a stored unit to the unit shown, and the shown unit's name: radians are
    shown in degrees (what a clinician and a controls reviewer read), everything else as stored.

    Parameters
    ----------
    units : str or None
        The stored unit (``rad``, ``rad/s``, ``N``, ``N m``, ...); ``None`` or ``"1"`` for a
        quantity without a unit.

    Returns
    -------
    tuple of (float, str)
        ``(scale, unit)``: the factor that turns a stored value into the shown one (180 / pi for
        ``rad`` and ``rad/s``, else 1) and the shown unit (``deg``, ``deg/s``, the stored unit,
        or an empty string for a quantity without a unit).
    """
    if units == "rad":
        return 180.0 / math.pi, "deg"
    if units == "rad/s":
        return 180.0 / math.pi, "deg/s"
    if units in (None, "1"):
        return 1.0, ""
    return 1.0, units


def metric_scale(ds: xr.Dataset, metric: str) -> tuple[float, str]:
    """:func:`unit_scale` of ``metric``'s units (its ``units`` attribute).

    Parameters
    ----------
    ds : xarray.Dataset
        A study's ``results.zarr`` (:func:`open_results`).
    metric : str
        A metric variable of ``ds``; without a ``units`` attribute, its unit in
        :data:`~rehab_ilc.simulation.datasets.METRIC_UNITS`.

    Returns
    -------
    tuple of (float, str)
        ``(scale, unit)``: stored unit -> shown unit, and the shown unit's name.
    """
    from ..simulation.datasets import METRIC_UNITS

    return unit_scale(ds[metric].attrs.get("units", METRIC_UNITS.get(metric)))


def metric_label(metric: str, unit: str) -> str:
    """An axis label: the metric's name and its unit (``RMS position error (deg)``).

    Parameters
    ----------
    metric : str
        The metric's variable name (``rms_error``); a name outside :data:`METRIC_NAMES` is shown
        with its underscores as spaces.
    unit : str
        The shown unit (:func:`unit_scale`); empty for none.

    Returns
    -------
    str
        The label, without parentheses when ``unit`` is empty.
    """
    name = METRIC_NAMES.get(metric, metric.replace("_", " "))
    return f"{name} ({unit})" if unit else name


def _columns(ds: xr.Dataset, metric: str) -> list[str]:
    dims = ds[metric].dims
    if "joint" in dims:
        return [f"joint {int(j)}" for j in ds["joint"].values]
    if "axis" in dims:
        return [f"axis {a}" for a in ds["axis"].values]
    return [""]


def _metric_array(ds: xr.Dataset, metric: str) -> np.ndarray:
    """``metric`` as (members, trials, columns) in its stored unit (one column without a pair)."""
    arr = np.asarray(ds[metric].values, dtype=float)
    return arr[:, :, None] if arr.ndim == 2 else arr


def grid_points(ds: xr.Dataset) -> list[dict[str, Any]]:
    """Every grid point's values (dotted key -> value), in the order of ``grid_point``: the
    product of the grid's values in the order of its keys.

    Parameters
    ----------
    ds : xarray.Dataset
        A study's ``results.zarr`` (:func:`open_results`), with its ``grid`` attribute.

    Returns
    -------
    list of dict
        One dict (dotted key -> value) per grid point; one empty point without a grid. A store
        without its ``grid`` attribute has its further points named by their index
        (``{"grid_point": g}``).
    """
    grid = _json_attr(ds, "grid", {}) or {}
    points = [dict(zip(grid, values, strict=True)) for values in itertools.product(*grid.values())]
    points = points or [{}]
    n = int(np.max(ds["grid_point"].values)) + 1 if ds.sizes.get("member", 0) else 1
    # a store without its grid attribute still has grid_point: name the points by their index
    points += [{"grid_point": g} for g in range(len(points), n)]
    return points


def _fmt_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt_value(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def grid_label(point: dict[str, Any]) -> str:
    """A grid point as text (``controller.kd = [8, 8]``).

    Parameters
    ----------
    point : dict
        A grid point's values, dotted key -> value (:func:`grid_points`).

    Returns
    -------
    str
        ``key = value`` items joined by commas; ``all members`` for an empty point (no grid).
    """
    return ", ".join(f"{k} = {_fmt_value(v)}" for k, v in point.items()) or "all members"


# ---------------------------------------------------------------- the numbers of a study


def convergence_bands(ds: xr.Dataset, metric: str | None = None, pooled: bool = False) -> dict[str, Any]:
    """The median and the 10-90 % band of ``metric`` versus trial, per grid point, over the
    members that ran to the end (status ``ok`` or ``force_stop``).

    Parameters
    ----------
    ds : xarray.Dataset
        A study's ``results.zarr`` (:func:`open_results`).
    metric : str, optional
        A per-trial metric; default :func:`primary_metric`.
    pooled : bool
        One band over every grid point's members instead of one per grid point.

    Returns
    -------
    dict
        ``metric``, ``unit`` (shown unit: deg for angles), ``scale`` (stored unit -> shown
        unit), ``k`` (trials, 1-based), ``columns`` (``joint 1``, ``joint 2``, or one empty
        column for a metric without a pair) and ``points``: per grid point its ``grid_point``
        index (-1 when pooled), ``label``, ``n`` (members summarised) and ``median``, ``p10``,
        ``p90`` and ``count`` (finite values), each (trials, columns) in the shown unit; NaN
        where no member has a value.
    """
    metric = metric or primary_metric(ds)
    if metric is None or metric not in ds.data_vars:
        raise StudyError(f"the study has no metric {metric!r} (no member has run a trial)")
    scale, unit = metric_scale(ds, metric)
    values = _metric_array(ds, metric) * scale
    status = np.asarray(ds["status"].values).astype(str)
    done = np.isin(status, COMPLETED)
    gp = np.asarray(ds["grid_point"].values)
    groups = [(-1, "all members", np.ones(len(status), bool))]
    if not pooled:
        groups = [(g, grid_label(pt), gp == g) for g, pt in enumerate(grid_points(ds))]
    points = []
    for g, label, sel in groups:
        v = values[sel & done]
        with warnings.catch_warnings():
            # a grid point whose members all failed has no band: NaN, and the figure says so
            warnings.simplefilter("ignore", RuntimeWarning)
            median = np.nanmedian(v, axis=0) if len(v) else np.full(values.shape[1:], np.nan)
            p10, p90 = np.nanpercentile(v, [10, 90], axis=0) if len(v) else (median, median)
        points.append(
            {
                "grid_point": g,
                "label": label,
                "n": int(len(v)),
                "median": median,
                "p10": p10,
                "p90": p90,
                "count": np.isfinite(v).sum(axis=0),
            }
        )
    return {
        "metric": metric,
        "unit": unit,
        "scale": scale,
        "k": np.asarray(ds["k"].values),
        "columns": _columns(ds, metric),
        "points": points,
    }


def failure_table(ds: xr.Dataset) -> list[dict[str, Any]]:
    """The members' statuses, counted per grid point.

    Parameters
    ----------
    ds : xarray.Dataset
        A study's ``results.zarr`` (:func:`open_results`).

    Returns
    -------
    list of dict
        One row per grid point: its ``grid_point`` index, ``label``, ``members`` and the count
        of each status (``ok``, ``force_stop``, ``diverged``, ``refused``, ``pending``), and
        ``refusal``: the most frequent reason the stability check gave for refusing a member
        there (empty if none).
    """
    status = np.asarray(ds["status"].values).astype(str)
    refusal = np.full(len(status), "", dtype=object)
    refused = np.flatnonzero(status == "refused")
    if len(refused) and "refusal" in ds:
        # only the refused members' texts are read: the whole column is 1.6 kB per member
        refusal[refused] = np.asarray(ds["refusal"].isel(member=refused).values).astype(str)
    gp = np.asarray(ds["grid_point"].values)
    rows = []
    for g, pt in enumerate(grid_points(ds)):
        sel = gp == g
        row: dict[str, Any] = {"grid_point": g, "label": grid_label(pt), "members": int(sel.sum())}
        for s in STATUS_ORDER:
            row[s] = int(np.sum(status[sel] == s))
        reasons, counts = np.unique(refusal[sel & (status == "refused")], return_counts=True)
        row["refusal"] = str(reasons[np.argmax(counts)]) if len(reasons) else ""
        rows.append(row)
    return rows


def final_values(
    ds: xr.Dataset, metric: str | None = None, trial: int | None = None, joints: str = "max", scaled: bool = True
) -> np.ndarray:
    """Each member's ``metric`` at ``trial``, its joints reduced to one value.

    Parameters
    ----------
    ds : xarray.Dataset
        A study's ``results.zarr`` (:func:`open_results`).
    metric : str, optional
        A per-trial metric; default :func:`primary_metric`.
    trial : int, optional
        The trial (1-based, a value of ``k``); default the last.
    joints : str, optional
        ``"max"``: the worse joint; any other value (``"mean"``): the joints' mean.
    scaled : bool, optional
        In the shown unit (degrees for angles) when true, else in the stored unit.

    Returns
    -------
    numpy.ndarray
        (members,) the values; NaN where the member has no such trial (pending, refused,
        diverged before it).

    Raises
    ------
    StudyError
        The study has no such metric (no member has run a trial), or did not run ``trial``.
    """
    metric = metric or primary_metric(ds)
    if metric is None or metric not in ds.data_vars:
        raise StudyError(f"the study has no metric {metric!r} (no member has run a trial)")
    ks = list(np.asarray(ds["k"].values))
    trial = int(ks[-1]) if trial is None else int(trial)
    if trial not in ks:
        raise StudyError(f"trial {trial}: the study ran trials {ks[0]}..{ks[-1]}")
    v = _metric_array(ds, metric)[:, ks.index(trial), :]
    # a member with one joint missing has no final value: NaN stays NaN in max and mean
    out = v.max(axis=1) if joints == "max" else v.mean(axis=1)
    return out * (metric_scale(ds, metric)[0] if scaled else 1.0)


def varied_parameters(ds: xr.Dataset) -> list[tuple[str, str, np.ndarray]]:
    """The numeric varied parameters, one per vector component.

    Keys whose values are not numbers (stored as JSON text) are left out, and ``noise.seed``
    when it takes fewer than 3 values (a seed is no parameter to correlate with, only a spread
    of them says something).

    Parameters
    ----------
    ds : xarray.Dataset
        A study's ``results.zarr`` (:func:`open_results`), with its ``varied`` attribute and a
        coordinate per varied key.

    Returns
    -------
    list of tuple of (str, str, numpy.ndarray)
        ``(label, origin, values)``: ``label`` the dotted key, indexed from 0 as in a config's
        list for a vector (``arm.masses[0]`` is joint 1's), ``origin`` ``population``, ``grid``
        or ``seeds``, and ``values`` a float array (members,).
    """
    varied = _json_attr(ds, "varied", {}) or {}
    out = []
    for key, origin in varied.items():
        if key not in ds.coords:
            continue
        arr = np.asarray(ds.coords[key].values)
        if arr.dtype.kind not in "biuf":
            continue
        arr = arr.astype(float)
        if key == "noise.seed" and len(np.unique(arr[np.isfinite(arr)])) < 3:
            continue
        if arr.ndim == 1:
            out.append((key, origin, arr))
        else:
            flat = arr.reshape(len(arr), -1)
            out += [(f"{key}[{i}]", origin, flat[:, i]) for i in range(flat.shape[1])]
    return out


def sensitivity(ds: xr.Dataset, metric: str | None = None) -> list[dict[str, Any]]:
    """The Spearman rank correlation between each varied parameter (:func:`varied_parameters`)
    and each member's final ``metric`` (its worse joint), over the members with finite values.

    A rank correlation, not a linear one: it says whether a larger parameter goes with a larger
    final error, whatever the shape.

    Parameters
    ----------
    ds : xarray.Dataset
        A study's ``results.zarr`` (:func:`open_results`).
    metric : str, optional
        A per-trial metric, taken at the last trial (:func:`final_values`); default
        :func:`primary_metric`.

    Returns
    -------
    list of dict
        One row per parameter that varies over those members (at least 3 of them):
        ``parameter``, ``origin``, ``rho`` (NaN when the final metric is constant), ``p`` (its
        p-value) and ``n``; sorted by ``|rho|``, largest first.

    Raises
    ------
    StudyError
        The study has no such metric (no member has run a trial).
    """
    from scipy.stats import spearmanr

    y = final_values(ds, metric)
    rows: list[dict[str, Any]] = []
    for label, origin, x in varied_parameters(ds):
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.sum() < 3 or np.ptp(x[ok]) == 0:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a constant final metric: rho is NaN, shown as such
            res = spearmanr(x[ok], y[ok])
        rows.append(
            {
                "parameter": label,
                "origin": origin,
                "rho": float(res.statistic),
                "p": float(res.pvalue),
                "n": int(ok.sum()),
            }
        )
    rows.sort(key=lambda r: -abs(float(r["rho"])) if math.isfinite(r["rho"]) else math.inf)
    return rows


def chunk_log(out: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """What each chunk done recorded (``DIR/chunks/*.json``).

    Parameters
    ----------
    out : path-like
        The study directory ``DIR``.

    Returns
    -------
    list of dict
        One record per chunk, in the order of the files' names (unreadable ones skipped):
        ``chunk``, ``members`` [start, stop), ``steps`` (control periods), ``seconds`` (its wall
        time) and ``worker``.
    """
    rows = []
    for p in sorted((Path(out) / CHUNKS).glob("*.json")):
        try:
            rows.append(json.loads(p.read_text()))
        except (OSError, ValueError):
            continue
    return rows


def study_summary(ds: xr.Dataset, out: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The study in a few numbers.

    Parameters
    ----------
    ds : xarray.Dataset
        A study's ``results.zarr`` (:func:`open_results`).
    out : path-like, optional
        The study directory, to add the chunks' log (:func:`chunk_log`).

    Returns
    -------
    dict
        ``members``, ``completed`` (whose chunk has run: not pending), the count of each status
        (``statuses``), ``trials`` (per member), the primary ``metric`` and its ``unit``,
        ``final_median`` and ``final_p90`` of each member's final value (worse joint, in the
        shown unit) over the ``final_n`` members that have one (NaN when none has), and, with
        ``out``, the chunks' log: ``chunks`` done, ``steps`` (control periods simulated) and
        ``seconds`` (the chunks' wall times summed: the compute spent, not the study's elapsed
        time).
    """
    status = np.asarray(ds["status"].values).astype(str)
    counts = {s: int(np.sum(status == s)) for s in STATUS_ORDER}
    summary: dict[str, Any] = {
        "members": int(len(status)),
        "completed": int(len(status) - counts["pending"]),
        "statuses": counts,
        "trials": int(ds.sizes.get("k", 0)),
    }
    metric = primary_metric(ds)
    summary["metric"] = metric
    summary["unit"] = metric_scale(ds, metric)[1] if metric else ""
    final = final_values(ds, metric) if metric else np.array([])
    final = final[np.isfinite(final)]
    summary["final_n"] = int(len(final))
    summary["final_median"] = float(np.median(final)) if len(final) else math.nan
    summary["final_p90"] = float(np.percentile(final, 90)) if len(final) else math.nan
    if out is not None:
        log = chunk_log(out)
        summary["chunks"] = len(log)
        summary["steps"] = int(sum(int(r.get("steps", 0)) for r in log))
        summary["seconds"] = float(sum(float(r.get("seconds", 0.0)) for r in log))
    return summary


def read_study(out: str | os.PathLike[str], ds: xr.Dataset | None = None) -> dict[str, Any]:
    """The resolved study of ``DIR``.

    Parameters
    ----------
    out : path-like
        The study directory ``DIR``.
    ds : xarray.Dataset, optional
        Its ``results.zarr`` (:func:`open_results`), read when ``study.toml`` is missing.

    Returns
    -------
    dict
        ``study.toml``'s tables ``study`` and ``base_config`` (from ``results.zarr``'s attributes
        when ``study.toml`` is missing).

    Raises
    ------
    StudyError
        ``DIR`` holds no ``study.toml`` and no ``ds`` is given, or ``study.toml`` cannot be read
        as TOML (:func:`~rehab_ilc.studies.spec.read_toml`).
    """
    path = Path(out) / STUDY_FILE
    if path.is_file():
        return read_toml(path, "DIR")
    if ds is None:
        raise StudyError(f"DIR: {out} holds no {STUDY_FILE}")
    return {"study": _json_attr(ds, "study", {}), "base_config": _json_attr(ds, "base_config", {})}


def _describe_dist(dist: dict[str, Any]) -> str:
    kind = dist.get("dist", "?")
    rest = {k: v for k, v in dist.items() if k != "dist"}
    f = _fmt_value
    vector = any(isinstance(rest.get(k), list | tuple) for k in ("low", "high"))
    if kind == "uniform" and vector:
        text = f"uniform, per component on [low, high): low {f(rest.get('low'))}, high {f(rest.get('high'))}"
    elif kind == "uniform":
        text = f"uniform on [{f(rest.get('low'))}, {f(rest.get('high'))})"
    elif kind == "integers":
        text = f"integers in [{f(rest.get('low'))}, {f(rest.get('high'))}]"
    elif kind == "choice":
        text = f"one of {f(rest.get('values'))}"
    elif kind == "normal":
        text = f"normal, mean {f(rest.get('mean'))}, std {f(rest.get('std'))}"
    elif kind == "lognormal":
        text = f"log-normal, mean {f(rest.get('mean'))}, sigma of the log {f(rest.get('sigma'))}"
    else:
        text = f"{kind}: " + ", ".join(f"{k} = {f(v)}" for k, v in rest.items())
    if kind in ("normal", "lognormal") and ("low" in rest or "high" in rest):
        text += f", truncated to [{f(rest.get('low', '-inf'))}, {f(rest.get('high', 'inf'))}]"
    return text


def describe_study(resolved: dict[str, Any], ds: xr.Dataset) -> list[tuple[str, str]]:
    """What a study is, as (what, value) rows.

    Parameters
    ----------
    resolved : dict
        The resolved study (:func:`read_study`): tables ``study`` and ``base_config``.
    ds : xarray.Dataset
        Its ``results.zarr`` (:func:`open_results`): the grid points, the members, the trials
        when the base config does not give them.

    Returns
    -------
    list of tuple of (str, str)
        ``(what, value)`` rows: its base (preset, config file, keys set), the controller (and
        its gains that are not varied), trials per member, the control period, the patient when
        enabled, the population and its varied keys, the grid, the seeds, the members in all,
        the chunk size and the ``rehab_ilc`` version that ran it.
    """
    study = resolved.get("study", {})
    cfg = resolved.get("base_config", {})
    base = study.get("base", {})
    pop = study.get("population", {})
    grid = study.get("grid", {})
    rows: list[tuple[str, str]] = [("preset", str(base.get("preset") or cfg.get("preset") or "(none)"))]
    if base.get("config"):
        rows.append(("base config file", str(base["config"])))
    for key, value in base.get("set", {}).items():
        rows.append((f"base: {key}", _fmt_value(value)))
    ctl = cfg.get("controller", {})
    rows.append(("controller", str(ctl.get("kind", "?"))))
    for gain in ("kp", "kd", "gamma"):
        if gain in ctl and f"controller.{gain}" not in grid and f"controller.{gain}" not in pop.get("vary", {}):
            rows.append((f"controller.{gain}", _fmt_value(ctl[gain])))
    sim = cfg.get("simulation", {})
    rows.append(("trials per member", str(sim.get("iterations", ds.sizes.get("k", "?")))))
    if "dt" in sim:
        rows.append(("control period", f"{float(sim['dt']) * 1e3:g} ms"))
    if cfg.get("patient", {}).get("enabled"):
        rows.append(("patient", "enabled (interaction with a simulated patient)"))
    rows.append(("population", f"{pop.get('size', 1)} members, seed {pop.get('seed', 0)}"))
    for key, dist in pop.get("vary", {}).items():
        rows.append((f"varied: {key}", _describe_dist(dist)))
    for key, values in grid.items():
        rows.append((f"grid: {key}", ", ".join(_fmt_value(v) for v in values)))
    if study.get("seeds"):
        rows.append(("noise seeds", ", ".join(str(s) for s in study["seeds"])))
    n_points = len(grid_points(ds))
    size, seeds = int(pop.get("size", 1)), len(study.get("seeds") or [1])
    product = f"{n_points} grid point(s) x {size} population member(s) x {seeds} seed(s)"
    rows.append(("members", f"{ds.sizes.get('member', 0)} ({product})"))
    rows.append(("members per chunk", str(study.get("chunk", "?"))))
    version = _json_attr(ds, "rehab_ilc")
    if version:
        rows.append(("rehab_ilc", str(version)))
    return rows


# ---------------------------------------------------------------- the numbers of a tuning


def read_tune(out: str | os.PathLike[str]) -> dict[str, Any]:
    """``DIR/tune.json`` of a tuning.

    Parameters
    ----------
    out : path-like
        The tuning directory ``DIR``.

    Returns
    -------
    dict
        The tuning's summary as ``tune.json`` holds it.

    Raises
    ------
    StudyError
        ``tune.json`` cannot be read or is not valid JSON.
    """
    path = Path(out) / TUNE_FILE
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise StudyError(f"DIR: cannot read {path} ({err.strerror or err})") from None
    except ValueError as err:
        raise StudyError(f"DIR: {path} is not valid JSON ({err})") from None


def _num(v: Any) -> float:
    try:
        return math.nan if v is None else float(v)
    except (TypeError, ValueError):
        return math.nan


def optimisation_history(tune: dict[str, Any]) -> dict[str, np.ndarray]:
    """Every trial of a tuning in order.

    Parameters
    ----------
    tune : dict
        The tuning's summary (:func:`read_tune`); its ``trials``.

    Returns
    -------
    dict of str to numpy.ndarray
        Each (trials,): ``number`` (from 1), ``value`` (the objective, in the tuning's stored
        unit; NaN for a trial that failed), ``feasible`` (met the constraints), ``complete``
        (state ``COMPLETE``) and ``best`` (the lowest value of the complete feasible trials so
        far; NaN before the first).
    """
    trials = sorted(tune.get("trials", []), key=lambda t: int(t.get("number", 0)))
    # numbered from 1 as the command's progress and summary count them; a trial an interruption
    # failed is not counted (a summary without "trial": Optuna's number, from 0, plus 1)
    trials = [t for t in trials if "trial" not in t or t["trial"] is not None]
    number = np.array([int(t.get("trial") or int(t.get("number", i)) + 1) for i, t in enumerate(trials)], dtype=int)
    value = np.array([_num(t.get("value")) for t in trials], dtype=float)
    feasible = np.array([bool(t.get("feasible", True)) for t in trials], dtype=bool)
    complete = np.array([t.get("state", "COMPLETE") == "COMPLETE" for t in trials], dtype=bool)
    counted = np.where(feasible & complete & np.isfinite(value), value, np.inf)
    best = np.minimum.accumulate(counted) if len(counted) else counted
    best = np.where(np.isfinite(best), best, np.nan)
    return {"number": number, "value": value, "feasible": feasible, "complete": complete, "best": best}


def parameter_importances(out: str | os.PathLike[str]) -> dict[str, float] | None:
    """The searched parameters' importances (Optuna's ``get_param_importances`` on the
    tuning's storage, normalised to sum to 1).

    Parameters
    ----------
    out : path-like
        The tuning directory, holding the Optuna storage.

    Returns
    -------
    dict of str to float or None
        Parameter name -> importance, largest first; ``None`` when there is no storage, Optuna
        is missing or there are too few complete trials to tell.
    """
    path = Path(out) / STORAGE
    if not path.is_file():
        return None
    try:
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        study = optuna.load_study(study_name=STUDY_NAME, storage=f"sqlite:///{path.resolve()}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # experimental-feature notices: not the reader's concern
            imp = optuna.importance.get_param_importances(study)
    except Exception:  # any failure here only costs the report one figure
        return None
    if not imp:
        return None
    return dict(sorted(((str(k), float(v)) for k, v in imp.items()), key=lambda kv: -kv[1]))


def objective_value(ds: xr.Dataset, objective: dict[str, Any]) -> tuple[float, int]:
    """A tuning's objective recomputed from a study's store, by the tuning's own rule
    (:func:`~rehab_ilc.studies.tune.statistic`: a member without the trial counts as infinitely
    bad).

    Parameters
    ----------
    ds : xarray.Dataset
        A study's ``results.zarr`` (:func:`open_results`).
    objective : dict
        The tuning's ``objective``: ``statistic`` (default ``p90``) over the members of
        ``metric`` (default :func:`primary_metric`) at ``trial`` (default the last), each
        member's value its worse joint or the joints' mean, as ``joints`` says.

    Returns
    -------
    tuple of (float, int)
        ``(value, members with a finite value)``, the value in the stored unit; ``(inf, 0)``
        when the study has no such metric.

    Raises
    ------
    StudyError
        The study did not run the objective's ``trial``.
    """
    from .tune import statistic

    metric = objective.get("metric") or primary_metric(ds)
    if metric is None or metric not in ds.data_vars:
        return math.inf, 0
    v = final_values(ds, metric, objective.get("trial"), objective.get("joints", "max"), scaled=False)
    return statistic(v, objective.get("statistic", "p90")), int(np.isfinite(v).sum())


def validation_table(tune: dict[str, Any], out: str | os.PathLike[str] | None = None) -> list[dict[str, Any]]:
    """The tuned gains against the base's on the held-out population.

    Parameters
    ----------
    tune : dict
        The tuning's summary (:func:`read_tune`): its ``validation``, ``objective`` and
        ``units``.
    out : path-like, optional
        The tuning directory: with it, the objective is also recomputed from the two
        validation stores (:func:`objective_value`: a reader can check the first row against
        the stores), when both exist.

    Returns
    -------
    list of dict
        Rows of ``quantity``, ``tuned``, ``base``, ``ratio`` (base / tuned: above 1 the tuned
        gains do better) and ``unit``: the objective as ``tune.json`` has it, the peak contact
        force (when recorded), the members per status (when recorded) and, with ``out``, the
        recomputed objective. Values in the tuning's stored unit (``tune.json``'s ``units``);
        no rows without a validation and without ``out``.
    """
    val = tune.get("validation") or {}
    obj = tune.get("objective", {})
    units = tune.get("units", "")
    stat = STATISTICS.get(obj.get("statistic", ""), obj.get("statistic", ""))
    joints = obj.get("joints", "max")
    what = f"{stat} of {obj.get('metric', '?')} at trial {obj.get('trial', 'last')} ({joints} over joints)"
    rows = []
    if val:
        rows.append(
            {
                "quantity": f"objective: {what}",
                "tuned": _num(val.get("tuned")),
                "base": _num(val.get("base")),
                "ratio": _num(val.get("ratio")),
                "unit": units,
            }
        )
        tf, bf = _num(val.get("tuned_max_force")), _num(val.get("base_max_force"))
        if math.isfinite(tf) or math.isfinite(bf):
            rows.append(
                {
                    "quantity": f"peak contact force (limit {_fmt_value(_num(val.get('force_limit')))} N)",
                    "tuned": tf,
                    "base": bf,
                    "ratio": bf / tf if tf else math.nan,
                    "unit": "N",
                }
            )
        tc, bc = val.get("tuned_counts") or {}, val.get("base_counts") or {}
        for s in STATUS_ORDER:
            if s in tc or s in bc:
                row = {"tuned": tc.get(s), "base": bc.get(s), "ratio": math.nan, "unit": "members"}
                rows.append({"quantity": f"members {s.replace('_', ' ')}", **row})
    if out is not None:
        dirs = {s: Path(out) / val.get(f"{s}_dir", f"validation/{s}") for s in ("tuned", "base")}
        if all((d / RESULTS).exists() for d in dirs.values()):
            got = {s: objective_value(open_results(d), obj) for s, d in dirs.items()}
            (t, nt), (b, nb) = got["tuned"], got["base"]
            rows.append(
                {
                    "quantity": f"objective recomputed from results.zarr (with the trial: {nt} tuned, {nb} base)",
                    "tuned": t,
                    "base": b,
                    "ratio": b / t if t else math.nan,
                    "unit": units,
                }
            )
    return rows


def _dotted_value(config: dict[str, Any], name: str) -> Any:
    """The value of a searched parameter's name (``controller.kp[0]``) in a config's plain data."""
    key, _, index = name.partition("[")
    node: Any = config
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    if index:
        try:
            return node[int(index.rstrip("]"))]
        except (TypeError, ValueError, IndexError):
            return None
    return node


# ---------------------------------------------------------------- figures


def _figure(nrows: int = 1, ncols: int = 1, figsize=(10, 4), **kw):
    from ..io.html import agg_figure

    fig = agg_figure(figsize, DPI)
    ax = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, ax


def _log_if_positive(ax, arrays) -> None:
    """A log y axis when every value is positive (errors fall by decades over the trials),
    labelled with plain numbers rather than powers of ten."""
    from matplotlib.ticker import LogFormatter

    vals = np.concatenate([np.ravel(a) for a in arrays]) if arrays else np.array([])
    vals = vals[np.isfinite(vals)]
    if len(vals) and np.all(vals > 0):
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(LogFormatter(labelOnlyBase=False))
        ax.yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False, minor_thresholds=(1.5, 0.6)))
        ax.tick_params(axis="y", which="minor", labelsize=7)


def _integer_x(ax) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def _band(ax, k, median, p10, p90, color, label="") -> None:
    prefix = f"{label}: " if label else ""
    ax.fill_between(k, p10, p90, color=color, alpha=0.25, lw=0, label=f"{prefix}10-90 %")
    ax.plot(k, median, "-", color=color, marker="o" if len(k) <= 30 else None, ms=3, label=f"{prefix}median")
    _integer_x(ax)


def _bands_figure(bands: dict[str, Any]) -> Figure:
    points = bands["points"][:MAX_BAND_ROWS]
    cols = bands["columns"]
    ylabel = metric_label(bands["metric"], bands["unit"])
    fig, ax = _figure(len(points), len(cols), figsize=(10, 0.9 + 2.5 * len(points)), sharex=True)
    k = bands["k"]
    for r, pt in enumerate(points):
        for c, col in enumerate(cols):
            a = ax[r, c]
            med, lo, hi = pt["median"][:, c], pt["p10"][:, c], pt["p90"][:, c]
            title = " - ".join(s for s in (pt["label"], col) if s) + f" (n = {pt['n']})"
            a.set_title(title, fontsize=9)
            if not np.isfinite(med).any():
                a.text(0.5, 0.5, "no member ran to the end here", ha="center", va="center", transform=a.transAxes)
                a.set_yticks([])
            else:
                _band(a, k, med, lo, hi, "#1565c0")
                _log_if_positive(a, [lo, hi, med])
                a.grid(True, which="major", alpha=0.3)
            a.set_ylabel(ylabel, fontsize=8)
            if r == len(points) - 1:
                a.set_xlabel("trial k")
    ax[0, 0].legend(fontsize=8, loc="upper right")
    fig.suptitle(f"{METRIC_NAMES.get(bands['metric'], bands['metric'])} per trial: median and 10-90 % band")
    h = fig.get_figheight()
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.55 / h, top=1 - 0.6 / h, hspace=0.45, wspace=0.25)
    return fig


def _failure_figure(rows: list[dict[str, Any]]) -> Figure:
    n = len(rows)
    fig, ax = _figure(1, 1, figsize=(min(14.0, max(6.0, 1.0 + 0.55 * n)), 4.2))
    a = ax[0, 0]
    x = np.arange(n)
    bottom = np.zeros(n)
    for s in STATUS_ORDER:
        frac = np.array([r[s] / r["members"] if r["members"] else 0.0 for r in rows])
        a.bar(x, frac, bottom=bottom, color=STATUS_COLORS[s], label=s.replace("_", " "), width=0.7)
        bottom += frac
    a.set_xticks(x)
    # every point by its values, a long one wrapped over lines (not some by value, some by number)
    labels = [textwrap.fill(r["label"], 28) or f"point {r['grid_point']}" for r in rows]
    a.set_xticklabels(labels, rotation=30 if n > 2 else 0, ha="right" if n > 2 else "center", fontsize=8)
    a.set_ylim(0, 1)
    a.set_ylabel("fraction of the grid point's members")
    a.set_xlabel("grid point")
    a.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    a.set_title("How the members ended, per grid point")
    fig.subplots_adjust(left=0.1, right=0.83, bottom=0.3 if n > 2 else 0.15, top=0.9)
    return fig


def _sensitivity_figure(rows: list[dict[str, Any]], xlabel: str) -> Figure:
    n = len(rows)
    fig, ax = _figure(1, 1, figsize=(9, 1.2 + 0.35 * n))
    a = ax[0, 0]
    y = np.arange(n)[::-1]
    rho = np.array([r["rho"] for r in rows])
    colors = ["#c62828" if v > 0 else "#1565c0" for v in np.nan_to_num(rho)]
    a.barh(y, np.nan_to_num(rho), color=colors, height=0.6)
    a.set_yticks(y)
    a.set_yticklabels([r["parameter"] for r in rows], fontsize=8)
    a.axvline(0, color="k", lw=0.8)
    a.set_xlim(-1, 1)
    a.set_xlabel(xlabel)
    a.grid(True, axis="x", alpha=0.3)
    fig.subplots_adjust(left=0.3, right=0.97, bottom=0.7 / fig.get_figheight(), top=1 - 0.25 / fig.get_figheight())
    return fig


def _history_figure(hist: dict[str, np.ndarray], scale: float, ylabel: str, base_value: float) -> Figure:
    fig, ax = _figure(1, 1, figsize=(10, 4.2))
    a = ax[0, 0]
    num, val, best = hist["number"], hist["value"] * scale, hist["best"] * scale
    ok = hist["complete"] & np.isfinite(val)
    feas = ok & hist["feasible"]
    a.plot(num[feas], val[feas], "o", color="#1565c0", ms=4, label="feasible trial")
    a.plot(
        num[ok & ~hist["feasible"]], val[ok & ~hist["feasible"]], "x", color="#c62828", ms=5, label="infeasible trial"
    )
    a.step(num, best, where="post", color="k", lw=1.2, label="best feasible so far")
    if math.isfinite(base_value):
        a.axhline(base_value * scale, color="#757575", ls="--", lw=1, label="the base's gains")
    _log_if_positive(a, [val[ok], best])
    a.set_xlabel("trial number")
    _integer_x(a)
    a.set_ylabel(ylabel)
    a.grid(True, which="major", alpha=0.3)
    a.legend(fontsize=8)
    a.set_title("Optimisation history")
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.13, top=0.9)
    return fig


def _importance_figure(imp: dict[str, float]) -> Figure:
    n = len(imp)
    fig, ax = _figure(1, 1, figsize=(9, 1.2 + 0.35 * n))
    a = ax[0, 0]
    y = np.arange(n)[::-1]
    a.barh(y, list(imp.values()), color="#455a64", height=0.6)
    a.set_yticks(y)
    a.set_yticklabels(list(imp), fontsize=8)
    a.set_xlabel("importance (normalised: the parameters' importances sum to 1)")
    a.set_xlim(0, max(1e-12, max(imp.values())) * 1.1)
    a.grid(True, axis="x", alpha=0.3)
    fig.subplots_adjust(left=0.3, right=0.97, bottom=0.7 / fig.get_figheight(), top=1 - 0.25 / fig.get_figheight())
    return fig


def _validation_figure(tuned: dict[str, Any], base: dict[str, Any]) -> Figure:
    cols = tuned["columns"]
    fig, ax = _figure(1, len(cols), figsize=(10, 4.2))
    k = tuned["k"]
    t, b = tuned["points"][0], base["points"][0]
    for c, col in enumerate(cols):
        a = ax[0, c]
        _band(a, base["k"], b["median"][:, c], b["p10"][:, c], b["p90"][:, c], "#757575", f"base (n = {b['n']})")
        _band(a, k, t["median"][:, c], t["p10"][:, c], t["p90"][:, c], "#1565c0", f"tuned (n = {t['n']})")
        _log_if_positive(a, [t["p10"][:, c], t["p90"][:, c], b["p10"][:, c], b["p90"][:, c]])
        a.set_title(col or tuned["metric"], fontsize=9)
        a.set_xlabel("trial k")
        a.set_ylabel(metric_label(tuned["metric"], tuned["unit"]), fontsize=8)
        a.grid(True, which="major", alpha=0.3)
    ax[0, 0].legend(fontsize=7)
    fig.suptitle("Held-out population: tuned gains vs the base's (median and 10-90 % band)")
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.13, top=0.85, wspace=0.28)
    return fig


# ---------------------------------------------------------------- the page's values


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.{digits}g}" if not math.isnan(v) else "-"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x, digits) for x in v) + "]"
    return str(v)


def _cells(rows: list[list[Any]] | list[tuple[Any, ...]]) -> list[list[Any]]:
    """Table rows of values as the template's cells: numbers formatted and right-aligned
    (:class:`~rehab_ilc.io.html.Cell`), everything else as text."""
    from ..io.html import Cell

    def cell(v: Any) -> Any:
        numeric = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
        return Cell(_fmt(v)) if numeric else _fmt(v)

    return [[cell(v) for v in row] for row in rows]


def _img(fig: Figure, alt: str) -> Any:
    from ..io.html import figure_img

    return figure_img(fig, alt, DPI)


def _study_view(out: str | os.PathLike[str]) -> dict[str, Any]:
    """What the study sections show of the study in ``out``: what it is, its status, the
    convergence bands, the failure rates, the sensitivity and the chunks' log."""
    out = Path(out)
    full = open_results(out)
    resolved = read_study(out, full)
    metric = primary_metric(full)
    # the primary metric read once, for every section (a large study's store is read lazily)
    ds = full.drop_vars([v for v in full.data_vars if v not in (metric, "status")]).load()
    summary = study_summary(ds, out)
    what = metric_label(metric, summary["unit"]) if metric else "primary metric"
    with_toml = out / STUDY_FILE
    return {
        "describe": _cells(describe_study(resolved, ds)),
        "study_toml": with_toml.read_text(encoding="utf-8") if with_toml.is_file() else None,
        "what": what,
        "status": _status_view(summary, what),
        "convergence": _convergence_view(ds, metric, summary["unit"]) if metric else None,
        "failures": _failure_view(full),
        "sensitivity": _sensitivity_view(ds, metric) if metric else None,
        "chunks": _chunk_cells(out),
    }


def _status_view(summary: dict, what: str) -> dict[str, Any]:
    """The members by status, the final metric's median and 90th percentile, the chunks done."""
    counts = summary["statuses"]
    rows: list[list[Any]] = [
        ["members", summary["members"]],
        ["completed (chunk run)", summary["completed"]],
        *[[f"status {s.replace('_', ' ')}", counts[s]] for s in STATUS_ORDER],
        ["trials per member", summary["trials"]],
        [f"final {what}: median (worse joint)", summary["final_median"]],
        [f"final {what}: 90th percentile (worse joint)", summary["final_p90"]],
        ["members with a final value", summary["final_n"]],
    ]
    if summary.get("chunks"):
        rows += [
            ["chunks done", summary["chunks"]],
            ["control steps simulated", summary["steps"]],
            ["chunk compute time summed (s)", summary["seconds"]],
        ]
    return {"rows": _cells(rows), "pending": counts["pending"], "members": summary["members"]}


def _convergence_view(ds, metric: str, unit: str) -> dict[str, Any]:
    """The median and 10-90 % band of ``metric`` versus trial, per grid point and joint, and
    each grid point's final median."""
    bands = convergence_bands(ds, metric)
    last = [
        [pt["label"], pt["n"], *[pt["median"][-1, c] for c in range(len(bands["columns"]))]] for pt in bands["points"]
    ]
    return {
        "figure": _img(_bands_figure(bands), f"convergence of {metric} per grid point"),
        "shown": MAX_BAND_ROWS,
        "points": len(bands["points"]),
        "head": ["grid point", "members", *[f"final median, {c or metric} ({unit})" for c in bands["columns"]]],
        "rows": _cells(last),
    }


def _failure_view(full) -> dict[str, Any]:
    """The fractions of members per status and grid point, and why the stability check refused."""
    failures = failure_table(full)
    return {
        "figure": _img(_failure_figure(failures), "fractions of members per status and grid point"),
        "head": ["grid point", "members", *[s.replace("_", " ") for s in STATUS_ORDER]],
        "rows": _cells([[r["label"], r["members"], *[r[s] for s in STATUS_ORDER]] for r in failures]),
        "reasons": _cells([[r["label"], r["refusal"]] for r in failures if r["refusal"]]),
    }


def _sensitivity_view(ds, metric: str) -> dict[str, Any]:
    """Spearman's rank correlation of each varied parameter with the final error."""
    sens = sensitivity(ds, metric)
    if not sens:
        return {"figure": None, "rows": []}
    xlabel = f"Spearman rank correlation rho with the final {METRIC_NAMES.get(metric, metric)}"
    return {
        "figure": _img(_sensitivity_figure(sens, xlabel), "Spearman rank correlations"),
        "rows": _cells([[r["parameter"], r["origin"], r["rho"], r["p"], r["n"]] for r in sens]),
    }


def _chunk_cells(out: Path) -> list[list[Any]]:
    """The chunks' log: members, control steps, seconds and worker of each."""
    return _cells(
        [
            [
                int(r.get("chunk", -1)),
                _span(r.get("members")),
                int(r.get("steps", 0)),
                float(r.get("seconds", math.nan)),
                str(r.get("worker", "")),
            ]
            for r in chunk_log(out)
        ]
    )


def _span(members: Any) -> str:
    """A chunk's members [start, stop) as its first and last index."""
    try:
        start, stop = (int(m) for m in members)
    except (TypeError, ValueError):
        return "?"
    return f"{start}..{stop - 1}" if stop - start > 1 else str(start)


def _tuning_view(out: str | os.PathLike[str]) -> dict[str, Any]:
    """What the tuning report shows of the tuning in ``out``: its objective, history,
    importances, best parameters and the validation, with the study view of the held-out
    population with the tuned gains."""
    out = Path(out)
    tune = read_tune(out)
    obj = tune.get("objective", {})
    units = tune.get("units", "")
    scale, shown = unit_scale(units or None)
    metric = obj.get("metric", "?")
    ylabel = f"{STATISTICS.get(obj.get('statistic', ''), obj.get('statistic', ''))} of " + metric_label(metric, shown)
    hist = optimisation_history(tune)
    history = None
    if len(hist["number"]):
        history = _img(_history_figure(hist, scale, ylabel, _num(tune.get("base_value"))), "optimisation history")
    imp = parameter_importances(out)
    return {
        "overview": _tuning_overview(tune, hist, ylabel, shown, scale),
        "history": history,
        "importances": {
            "figure": _img(_importance_figure(imp), "parameter importances"),
            "rows": _cells([[k, v] for k, v in imp.items()]),
        }
        if imp
        else None,
        "best": _best_view(tune, out),
        "validation": _validation_view(tune, out, units, (scale, shown)),
    }


def _tuning_overview(tune: dict, hist: dict, ylabel: str, shown: str, scale: float) -> list[list[Any]]:
    """The objective, the sampler, the trials run, complete and feasible, the best value."""
    obj, best = tune.get("objective", {}), tune.get("best") or {}
    return _cells(
        [
            ["objective", f"minimise the {ylabel}"],
            ["at trial", obj.get("trial", "last")],
            ["over the joints", obj.get("joints", "max")],
            ["sampler", tune.get("sampler", "?")],
            ["trials", len(hist["number"])],
            ["complete", int(hist["complete"].sum())],
            ["complete and feasible", int((hist["complete"] & hist["feasible"]).sum())],
            ["best trial", best.get("trial", None if best.get("number") is None else int(best["number"]) + 1)],
            [f"best value ({shown})" if shown else "best value", _num(best.get("value")) * scale],
            [f"base gains' value ({shown})" if shown else "base gains' value", _num(tune.get("base_value")) * scale],
        ]
    )


def _best_view(tune: dict, out: Path) -> dict[str, Any] | None:
    """The best trial's parameters and the gains they make, beside the base config's; None
    without a complete feasible trial."""
    best = tune.get("best") or {}
    params = best.get("params") or {}
    if not params:
        return None
    base_dir = out / (tune.get("validation") or {}).get("base_dir", "validation/base")
    base_cfg = read_study(base_dir).get("base_config", {}) if (base_dir / STUDY_FILE).is_file() else {}
    gains = best.get("gains") or {}
    return {
        "params": _cells([[name, v, _dotted_value(base_cfg, name)] for name, v in params.items()]),
        "gains": _cells([[k, v, _dotted_value(base_cfg, k)] for k, v in gains.items()]),
    }


def _validation_view(tune: dict, out: Path, units: str, shown_as: tuple) -> dict[str, Any] | None:
    """The tuned and the base gains on the held-out population, the bands of both, and the
    study view of the population with the tuned gains (None while its stores are missing);
    None before the validation."""
    val = tune.get("validation") or {}
    if not val:
        return None
    scale, shown = shown_as

    def in_shown_unit(r, v):
        return v * scale if r["unit"] == units and isinstance(v, (int, float)) else v

    rows = [
        [
            r["quantity"],
            in_shown_unit(r, r["tuned"]),
            in_shown_unit(r, r["base"]),
            r["ratio"],
            shown if r["unit"] == units else r["unit"],
        ]
        for r in validation_table(tune, out)
    ]
    view: dict[str, Any] = {"size": val.get("size", "?"), "seed": val.get("seed", "?"), "rows": _cells(rows)}
    view["figure"] = view["study"] = None
    dirs = {s: out / val.get(f"{s}_dir", f"validation/{s}") for s in ("tuned", "base")}
    if all((d / RESULTS).exists() for d in dirs.values()):
        dsets = {s: open_results(d) for s, d in dirs.items()}
        vm = tune.get("objective", {}).get("metric")
        if not vm or any(vm not in d.data_vars for d in dsets.values()):
            vm = primary_metric(dsets["tuned"])
        if vm and all(vm in d.data_vars for d in dsets.values()):
            tb, bb = (convergence_bands(dsets[s], vm, pooled=True) for s in ("tuned", "base"))
            view["figure"] = _img(_validation_figure(tb, bb), "tuned vs base convergence on the held-out population")
        view["study"] = _study_view(dirs["tuned"])
    return view


def render_report(out: str | os.PathLike[str]) -> str:
    """The HTML text of the report of the study or the tuning in ``out`` (the templates
    ``studies/templates/study.html.j2`` and ``tuning.html.j2``).

    Parameters
    ----------
    out : path
        A study directory or a tuning directory (with ``tune.json``).

    Returns
    -------
    str
        The HTML: inline CSS, inline PNG figures, no script and nothing fetched.
    """
    from ..io.html import render

    out = Path(out)
    name = out.resolve().name
    if (out / TUNE_FILE).is_file():
        tune = read_tune(out)
        obj = tune.get("objective", {})
        title = f"Gain tuning report: {obj.get('metric', '?')}, {STATISTICS.get(obj.get('statistic', ''), '?')}"
        return render("rehab_ilc.studies", "tuning.html.j2", title=title, directory=name, t=_tuning_view(out))
    ds = open_results(out)
    resolved = read_study(out, ds)
    preset = resolved.get("base_config", {}).get("preset") or "custom"
    kind = resolved.get("base_config", {}).get("controller", {}).get("kind", "?")
    title = f"Study report: {preset} preset, {kind} controller, {ds.sizes.get('member', 0)} members"
    return render("rehab_ilc.studies", "study.html.j2", title=title, directory=name, s=_study_view(out))


def write_report(out: str | os.PathLike[str]) -> Path:
    """Write ``out/report.html``, the self-contained report of the study or the tuning (when
    ``out/tune.json`` exists) in ``out``; returns its path.

    Parameters
    ----------
    out : path
        A study directory (``study.toml``, ``results.zarr``) or a tuning directory
        (``tune.json``, ``validation/tuned``, ``validation/base``).

    Returns
    -------
    pathlib.Path
        ``out/report.html``.
    """
    text = render_report(out)
    path = Path(out) / REPORT
    write_text_atomic(path, text)
    return path
