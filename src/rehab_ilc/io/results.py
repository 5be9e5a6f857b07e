"""Results on disk: ``config.toml``, ``results.nc`` (netCDF via xarray), ``summary.json``.

``results.nc`` has dimensions ``trial``, ``time``, ``joint`` (and ``param`` for theta):

* per sample: ``q_des``, ``qd_des`` (rad, rad/s);
* per trial and sample: ``q``, ``qd`` (true state), ``e``, ``ed`` (true errors
  ``q_d - q``), ``e_meas``, ``ed_meas`` (what the controller saw), ``tau`` (N m),
  ``u_ff`` (PID-ILC feedforward used in the trial, N m), ``theta`` (AILC estimate);
* per trial: ``rms_error``, ``max_error``, ``rms_velocity_error``, ``energy``,
  ``completed`` (False for a trial cut by divergence, whose rows after the stop are NaN).

Attributes carry the resolved configuration (JSON) and the divergence record.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _drop_none(d):
    if isinstance(d, dict):
        return {k: _drop_none(v) for k, v in d.items() if v is not None}
    if isinstance(d, list):
        return [_drop_none(v) for v in d]
    return d


def config_toml(cfg) -> str:
    """The resolved configuration as TOML (keys left at None are omitted: TOML has no null)."""
    import tomli_w

    return tomli_w.dumps(_drop_none(cfg.to_dict()))


def session_dataset(result):
    """xarray Dataset of a :class:`~rehab_ilc.simulation.session.SessionResult`."""
    import xarray as xr

    traj = result.trajectory
    trials = result.trials
    k = np.arange(1, len(trials) + 1)
    stack = lambda name: np.stack([getattr(t, name) for t in trials]) if trials else np.zeros((0, traj.n_samples, 2))
    q, qd = stack("q"), stack("qd")
    data = {
        "q_des": (("time", "joint"), traj.q),
        "qd_des": (("time", "joint"), traj.qd),
        "q": (("trial", "time", "joint"), q),
        "qd": (("trial", "time", "joint"), qd),
        "e": (("trial", "time", "joint"), traj.q[None] - q),
        "ed": (("trial", "time", "joint"), traj.qd[None] - qd),
        "e_meas": (("trial", "time", "joint"), stack("e_meas")),
        "ed_meas": (("trial", "time", "joint"), stack("ed_meas")),
        "tau": (("trial", "time", "joint"), stack("tau")),
        "u_ff": (("trial", "time", "joint"), stack("u_ff")),
        "completed": (("trial",), np.array([t.completed for t in trials], dtype=np.int8)),
    }
    if trials and trials[0].theta.shape[1] > 0:
        data["theta"] = (("trial", "time", "param"), stack("theta"))
    nan2 = np.full((len(trials), 2), np.nan)
    nan1 = np.full(len(trials), np.nan)
    metric_arrays = {"rms_error": nan2.copy(), "max_error": nan2.copy(), "rms_velocity_error": nan2.copy(), "energy": nan1.copy()}
    for it in result.iterations:
        for name, arr in metric_arrays.items():
            arr[it["k"] - 1] = it[name]
    for name, arr in metric_arrays.items():
        data[name] = (("trial", "joint") if arr.ndim == 2 else ("trial",), arr)
    ds = xr.Dataset(data, coords={"trial": k, "time": traj.t, "joint": [1, 2]})
    units = {"q": "rad", "qd": "rad/s", "q_des": "rad", "qd_des": "rad/s", "e": "rad", "ed": "rad/s",
             "e_meas": "rad", "ed_meas": "rad/s", "tau": "N m", "u_ff": "N m", "time": "s",
             "rms_error": "rad", "max_error": "rad", "rms_velocity_error": "rad/s"}
    for name, u in units.items():
        ds[name].attrs["units"] = u
    ds.attrs["config"] = json.dumps(result.config.to_dict())
    ds.attrs["preset"] = result.config.preset or ""
    ds.attrs["diverged"] = int(result.diverged)
    ds.attrs["diverged_at"] = json.dumps(result.diverged_at)
    return ds


def write_outputs(result, out_dir, figures: bool = True) -> Path:
    """Write config.toml, results.nc, summary.json and the figures into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(config_toml(result.config))
    # summary first: it is small and must survive a failure further on
    (out / "summary.json").write_text(json.dumps(result.summary(), indent=2))
    result.to_dataset().to_netcdf(out / "results.nc", engine="netcdf4")
    if figures:
        from ..analysis.figures import session_figures

        session_figures(result, out)
    return out


def open_results(path):
    """Open a ``results.nc`` written by :func:`write_outputs` as an xarray Dataset."""
    import xarray as xr

    return xr.load_dataset(path, engine="netcdf4")
