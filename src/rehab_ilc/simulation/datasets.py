"""A session's results as xarray Datasets: everything ``results.nc`` holds
(:func:`session_dataset`), the per-trial metrics (:func:`metrics_dataset`, of a batch
:func:`batch_metrics_dataset`) and one trial's time series (:func:`trial_dataset`), with SI
units in each variable's attrs. What ``SessionResult.to_dataset``, ``.metrics`` and ``.trial``
return; :mod:`rehab_ilc.io.results` writes the same to disk. The variables are listed there.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ..analysis.figures import Results

if TYPE_CHECKING:
    import xarray as xr


class SessionData(Results, Protocol):
    """What the datasets read of a session's results (a
    :class:`~rehab_ilc.simulation.result.SessionResult` is one): what the figures read, and
    the desired contact force (N+1, 2) (N; None without a patient), the divergence record and
    the events."""

    @property
    def desired_force(self) -> np.ndarray | None: ...
    @property
    def diverged(self) -> bool: ...
    @property
    def diverged_at(self) -> dict | None: ...
    @property
    def events(self) -> list[dict]: ...


UNITS = {
    "q": "rad",
    "qd": "rad/s",
    "qdd": "rad/s^2",
    "q_des": "rad",
    "qd_des": "rad/s",
    "e": "rad",
    "ed": "rad/s",
    "e_meas": "rad",
    "ed_meas": "rad/s",
    "tau": "N m",
    "tau_cmd": "N m",
    "u_ff": "N m",
    "time": "s",
    "rms_error": "rad",
    "max_error": "rad",
    "rms_velocity_error": "rad/s",
    "q_h": "rad",
    "force": "N",
    "force_meas": "N",
    "force_des": "N",
    "rms_contact_force": "N",
    "max_contact_force": "N",
    "rms_impedance_residual": "N m",
    "pressure": "bar",
    "pressure_cmd": "bar",
    "max_pressure": "bar",
}


def _per_trial_parts(iterations: list[dict], ks: np.ndarray) -> dict:
    """``results.nc``'s per-trial metrics, ``{name: (dims, array)}`` on ``k`` (trials ``ks``):
    the tracking errors and the energy always, the others when a trial has them (NaN where a
    trial has not)."""
    data = {}
    per_trial = {
        "rms_error": 2,
        "max_error": 2,
        "rms_velocity_error": 2,
        "energy": 0,
        "rms_contact_force": 2,
        "max_contact_force": 2,
        "rms_impedance_residual": 2,
        "max_pressure": 0,
    }
    for name, width in per_trial.items():
        if not any(name in it for it in iterations) and name not in (
            "rms_error",
            "max_error",
            "rms_velocity_error",
            "energy",
        ):
            continue
        arr = np.full((len(ks), width) if width else len(ks), np.nan)
        for row, it in enumerate(iterations):
            if name in it:
                arr[row] = it[name]
        data[name] = (("k", METRIC_AXIS.get(name, "joint")) if width else ("k",), arr)
    return data


def dataset_parts(result):
    """What ``results.nc`` holds, for either writer.

    Parameters
    ----------
    result : SessionData
        The session's results (a :class:`~rehab_ilc.simulation.result.SessionResult`).

    Returns
    -------
    tuple of dict
        ``(data, coords, attrs)``: ``data`` as ``{name: (dims, array)}``, ``coords`` as
        ``{dim: values}``, ``attrs`` the file's attributes (the variables' units are
        :data:`UNITS`).
    """
    traj = result.trajectory
    cfg = result.config
    trials = result.trials  # those that kept their time series (simulation.keep_trials)

    def stack(name):
        return np.stack([getattr(t, name) for t in trials])

    tj = ("trial", "time", "joint")
    data = {
        "q_des": (("time", "joint"), traj.q),
        "qd_des": (("time", "joint"), traj.qd),
        "completed": (("trial",), np.array([t.completed for t in trials], dtype=np.int8)),
    }
    if trials:
        q, qd = stack("q"), stack("qd")
        data.update(
            {
                "q": (tj, q),
                "qd": (tj, qd),
                "qdd": (tj, stack("qdd")),
                "e": (tj, traj.q[None] - q),
                "ed": (tj, traj.qd[None] - qd),
                "e_meas": (tj, stack("e_meas")),
                "ed_meas": (tj, stack("ed_meas")),
                "tau_cmd": (tj, stack("tau_cmd")),
                "tau": (tj, stack("tau")),
                "u_ff": (tj, stack("u_ff")),
            }
        )
        if trials[0].theta.shape[1] > 0:
            data["theta"] = (("trial", "time", "param"), stack("theta"))
        if cfg.patient.enabled:
            data.update(
                {
                    "q_h": (tj, stack("q_h")),
                    "force": (("trial", "time", "axis"), stack("force")),
                    "force_meas": (("trial", "time", "axis"), stack("force_meas")),
                    "force_des": (("time", "axis"), result.desired_force),
                    "yielded": (("trial", "time"), stack("yielded").astype(np.int8)),
                    "patient_stiffness_factor": (("trial",), np.array([t.stiffness_factor for t in trials])),
                }
            )
        if cfg.actuator.kind == "pam":
            data["pressure"] = (("trial", "time", "muscle"), stack("pressure"))
            data["pressure_cmd"] = (("trial", "time", "muscle"), stack("pressure_cmd"))
    # per-trial metrics on their own dimension k: every trial has them, kept or not
    ks = np.array([it["k"] for it in result.iterations], dtype=int)
    data.update(_per_trial_parts(result.iterations, ks))
    coords = {"trial": np.array([t.k for t in trials], dtype=int), "k": ks, "time": traj.t, "joint": [1, 2]}
    if cfg.patient.enabled:
        coords["axis"] = ["x", "y"]
    if cfg.actuator.kind == "pam":
        coords["muscle"] = ["j1_flexor", "j1_extensor", "j2_flexor", "j2_extensor"]
    attrs = {
        "config": json.dumps(cfg.to_dict()),
        "preset": cfg.preset or "",
        "diverged": int(result.diverged),
        "diverged_at": json.dumps(result.diverged_at),
        "events": json.dumps(result.events),
    }
    return data, coords, attrs


# units of the per-trial metrics that UNITS does not name
METRIC_UNITS = {**UNITS, "max_contact_force_norm": "N", "energy": "1", "patient_stiffness_factor": "1"}
# per-trial metrics of two values, on the joints unless named here
METRIC_AXIS = {"rms_contact_force": "axis", "max_contact_force": "axis"}


def metrics_dataset(result: SessionData) -> xr.Dataset:
    """Every per-trial metric of a session as an xarray Dataset.

    Parameters
    ----------
    result : SessionData
        The session's results (a :class:`~rehab_ilc.simulation.result.SessionResult`).

    Returns
    -------
    xarray.Dataset
        The metrics on dimension ``k`` (the trial, 1-based), with ``joint`` (1, 2) or ``axis``
        (x, y) for those of two values; units in each variable's attrs. Booleans
        (``energy_non_increasing``) as bool.
    """

    its = result.iterations
    ks = np.array([it["k"] for it in its], dtype=int)
    names = [n for n in dict.fromkeys(n for it in its for n in it) if n != "k"]
    data: dict[str, tuple[tuple[str, ...], np.ndarray]] = {}
    for name in names:
        values = [it.get(name) for it in its]
        width = next((len(v) for v in values if isinstance(v, (list, tuple))), 0)
        if any(isinstance(v, bool) for v in values):
            data[name] = (("k",), np.array([bool(v) for v in values]))
            continue
        arr = np.full((len(ks), width) if width else len(ks), np.nan)
        for row, v in enumerate(values):
            if v is not None:
                arr[row] = v
        data[name] = ((("k", METRIC_AXIS.get(name, "joint")) if width else ("k",)), arr)
    ds = _metrics_with_units(data, {"k": ks, "joint": [1, 2]}, names)
    ds.attrs["preset"] = result.config.preset or ""
    return ds


def _metrics_with_units(data: dict, coords: dict[str, Any], names: list[str]) -> xr.Dataset:
    """The metrics' Dataset: ``axis`` (x, y) among the coordinates when a metric is per axis,
    units in each variable's attrs."""
    import xarray as xr

    if any(METRIC_AXIS.get(n) for n in names):
        coords["axis"] = ["x", "y"]
    ds = xr.Dataset(data, coords=coords)
    for name in ds.data_vars:
        if name in METRIC_UNITS:
            ds[name].attrs["units"] = METRIC_UNITS[name]
    return ds


def batch_metrics_dataset(sessions: Sequence[SessionData]) -> xr.Dataset:
    """Every per-trial metric of many sessions as one xarray Dataset, filled array by array:
    what stacking each session's :func:`metrics_dataset` along ``member`` gives, without a
    Dataset per member.

    Parameters
    ----------
    sessions : sequence of SessionData
        The sessions' results, one per member, in order.

    Returns
    -------
    xarray.Dataset
        The metrics on ``member`` x ``k`` (x ``joint`` or ``axis``): NaN where a member has no
        such trial; a boolean metric becomes float when some member lacks a trial.
    """

    per = [s.iterations for s in sessions]
    ks = np.array(sorted({it["k"] for its in per for it in its}), dtype=int)
    row = {int(k): r for r, k in enumerate(ks)}
    names = [n for n in dict.fromkeys(n for its in per for it in its for n in it) if n != "k"]
    data: dict[str, tuple[tuple[str, ...], np.ndarray]] = {}
    for name in names:
        sample = next(it[name] for its in per for it in its if it.get(name) is not None)
        width = len(sample) if isinstance(sample, (list, tuple)) else 0
        flag = isinstance(sample, bool)
        arr = np.full((len(per), len(ks), width) if width else (len(per), len(ks)), np.nan)
        for b, its in enumerate(per):
            for it in its:
                v = it.get(name)
                if v is not None:
                    arr[b, row[it["k"]]] = v
        if flag and not np.isnan(arr).any():
            arr = arr.astype(bool)
        dims = ("member", "k", METRIC_AXIS.get(name, "joint")) if width else ("member", "k")
        data[name] = (dims, arr)
    ds = _metrics_with_units(data, {"member": np.arange(len(per)), "k": ks, "joint": [1, 2]}, names)
    presets = {s.config.preset or "" for s in sessions}
    if len(presets) == 1:
        ds.attrs["preset"] = presets.pop()
    return ds


def trial_dataset(result: SessionData, k: int) -> xr.Dataset:
    """The time series of one trial as an xarray Dataset.

    Parameters
    ----------
    result : SessionData
        The session's results (a :class:`~rehab_ilc.simulation.result.SessionResult`).
    k : int
        The trial, 1-based.

    Returns
    -------
    xarray.Dataset
        The trial's series on ``time`` (s) with ``joint``, ``axis``, ``muscle`` and ``param`` as
        :func:`session_dataset` names them, the desired trajectory included.

    Raises
    ------
    KeyError
        The session did not run trial ``k``, or ``k`` is not one of the trials kept
        (``simulation.keep_trials``; the message names those kept).
    """

    log = next((t for t in result.trials if t.k == k), None)
    if log is None:
        kept = [t.k for t in result.trials]
        ran = [t["k"] for t in result.iterations]
        if not ran or not 1 <= k <= max(ran, default=0) + (not result.trials[-1].completed if result.trials else 0):
            raise KeyError(f"trial {k}: the session ran trials 1 to {max(ran, default=0)}")
        raise KeyError(
            f"trial {k}: its time series was not kept (simulation.keep_trials = "
            f"{result.config.simulation.keep_trials!r}); kept: {kept}"
        )
    ds = session_dataset(_OneTrial(result, log)).isel(trial=0).drop_vars("trial")
    ds = ds.drop_dims("k")
    ds.attrs = {"trial": k, "completed": int(log.completed), "preset": result.config.preset or ""}
    return ds


class _OneTrial:
    """A view of ``result`` with one trial and no per-trial metrics (for :func:`trial_dataset`)."""

    def __init__(self, result, log):
        self.trajectory, self.config, self.desired_force = result.trajectory, result.config, result.desired_force
        self.trials, self.iterations = [log], []
        self.diverged, self.diverged_at, self.events = result.diverged, result.diverged_at, []


def session_dataset(result: SessionData) -> xr.Dataset:
    """xarray Dataset of a :class:`~rehab_ilc.simulation.result.SessionResult`.

    Parameters
    ----------
    result : SessionData
        The session's results.

    Returns
    -------
    xarray.Dataset
        What ``results.nc`` holds (:func:`dataset_parts`), with units in each variable's attrs.
    """
    import xarray as xr

    data, coords, attrs = dataset_parts(result)
    ds = xr.Dataset(data, coords=coords)
    for name, u in UNITS.items():
        if name in ds:
            ds[name].attrs["units"] = u
    ds.attrs.update(attrs)
    return ds
