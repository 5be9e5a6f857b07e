"""Results on disk: ``config.toml``, ``results.nc`` (netCDF-4, written with netCDF4, read with
xarray), ``summary.json``.

``results.nc`` has dimensions ``trial`` (the trials whose time series were kept), ``k``
(every trial, for the per-trial metrics), ``time``, ``joint`` (and ``param`` for theta):

* per sample: ``q_des``, ``qd_des`` (rad, rad/s);
* per trial and sample: ``q``, ``qd``, ``qdd`` (true state), ``e``, ``ed`` (true errors
  ``q_d - q``), ``e_meas``, ``ed_meas`` (the tracking errors the law used), ``tau_cmd`` (the
  law's torque) and ``tau`` (what the actuator delivered, N m), ``u_ff`` (PID-ILC
  feedforward), ``theta`` (AILC estimate); with a patient ``q_h`` (the limb), ``force``,
  ``force_meas`` (true and measured contact force, dimension ``axis`` x, y, N),
  ``yielded``; with muscles ``pressure``, ``pressure_cmd`` (bar, dimension ``muscle``);
* per trial, on dimension ``k`` (every trial, also those whose time series were not kept,
  ``simulation.keep_trials``): ``rms_error``, ``max_error``, ``rms_velocity_error``, ``energy``, with a patient
  ``rms_contact_force``, ``max_contact_force``, ``rms_impedance_residual``,
  ``patient_stiffness_factor``, with muscles ``max_pressure``, and ``completed`` (False for a
  trial cut by divergence, whose rows after the stop are NaN).

Attributes carry the resolved configuration (JSON) and the divergence record.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..simulation.datasets import UNITS, dataset_parts

if TYPE_CHECKING:
    import xarray as xr

    from ..simulation.result import SessionResult
    from .config import Config


def _drop_none(d):
    if isinstance(d, dict):
        return {k: _drop_none(v) for k, v in d.items() if v is not None}
    if isinstance(d, list):
        return [_drop_none(v) for v in d]
    return d


def config_toml(cfg: Config) -> str:
    """The resolved configuration as TOML (keys left at None are omitted: TOML has no null).

    Parameters
    ----------
    cfg : Config
        The validated configuration.

    Returns
    -------
    str
        The TOML text (``config.toml``), which :func:`~rehab_ilc.io.config.load_config` reads
        back into the same configuration.
    """
    import tomli_w

    return tomli_w.dumps(_drop_none(cfg.to_dict()))


def write_netcdf(result: SessionResult, path: str | os.PathLike[str]) -> None:
    """``results.nc`` of ``result`` with netCDF4 itself: what
    :func:`~rehab_ilc.simulation.datasets.session_dataset` ``(result).to_netcdf``
    writes, variable for variable, as :func:`open_results` reads it back (tested), without
    importing xarray and pandas (half a second of every ``rehab-ilc simulate``).

    Parameters
    ----------
    result : SessionResult
        The session whose data, coordinates and attributes are written.
    path : path-like
        The netCDF-4 file to write (created or truncated, not atomically: see
        :func:`write_results`).
    """
    import netCDF4

    data, coords, attrs = dataset_parts(result)
    sizes = {dim: len(v) for dim, v in coords.items()}
    for dims, arr in data.values():
        sizes.update({d: n for d, n in zip(dims, np.shape(arr), strict=False) if d not in sizes})
    with netCDF4.Dataset(path, "w", format="NETCDF4") as nc:
        for dim, n in sizes.items():
            # a dimension of length 0 (no trial kept) can only be an unlimited one in netCDF
            nc.createDimension(dim, n if n > 0 else None)

        def put(name, dims, arr):
            arr = np.asarray(arr)
            if arr.dtype.kind == "U":  # labels: variable-length strings, as xarray writes them
                var = nc.createVariable(name, str, dims)
                if arr.size:
                    var[:] = arr.astype(object)
            else:
                var = nc.createVariable(name, arr.dtype, dims, fill_value=np.nan if arr.dtype.kind == "f" else None)
                if arr.size:
                    var[:] = arr
            if name in UNITS:
                var.units = UNITS[name]

        for dim, values in coords.items():
            put(dim, (dim,), np.asarray(values))
        for name, (dims, arr) in data.items():
            put(name, dims, arr)
        nc.setncatts(attrs)


def write_summary(result: SessionResult, out_dir: str | os.PathLike[str]) -> Path:
    """``summary.json`` of ``result`` in ``out_dir``, replaced in one step (the old file or the
    whole new one, never a part).

    Parameters
    ----------
    result : SessionResult
        The session; its ``summary()`` is written as indented JSON.
    out_dir : path-like
        An existing directory.

    Returns
    -------
    pathlib.Path
        The path of ``summary.json``.
    """
    from .outdir import write_text_atomic

    path = Path(out_dir) / "summary.json"
    write_text_atomic(path, json.dumps(result.summary(), indent=2))
    return path


def write_results(result: SessionResult, out_dir: str | os.PathLike[str]) -> Path:
    """``results.nc`` of ``result`` in ``out_dir``, replaced in one step like :func:`write_summary`.

    Parameters
    ----------
    result : SessionResult
        The session, written by :func:`write_netcdf`.
    out_dir : path-like
        An existing directory.

    Returns
    -------
    pathlib.Path
        The path of ``results.nc``.
    """
    from .outdir import atomic_file

    path = Path(out_dir) / "results.nc"
    with atomic_file(path) as tmp:
        write_netcdf(result, tmp)
    return path


def write_outputs(result: SessionResult, out_dir: str | os.PathLike[str], figures: bool = True) -> Path:
    """Write config.toml, results.nc, summary.json and the figures into ``out_dir``.

    Each of the first three replaces its file in one step, so a directory that is written
    into in place (a real-time recording) never holds part of one. A command that writes a
    fresh result writes it into :func:`rehab_ilc.io.outdir.atomic_output_dir`'s temporary
    directory instead, so that the whole directory is one run's.

    Parameters
    ----------
    result : SessionResult
        The session to write; its ``config`` becomes ``config.toml``.
    out_dir : path-like
        The output directory, created with its parents if absent.
    figures : bool, optional
        Also draw the session's figures (and, with a patient, the interaction figures) into
        ``out_dir``.

    Returns
    -------
    pathlib.Path
        ``out_dir`` as a :class:`~pathlib.Path`.
    """
    from .outdir import write_text_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "config.toml", config_toml(result.config))
    # summary first: it is small and must survive a failure further on
    write_summary(result, out)
    write_results(result, out)
    if figures:
        from ..analysis.figures import interaction_figures, session_figures

        session_figures(result, out)
        if result.config.patient.enabled:
            interaction_figures(result, out)
    return out


def open_results(path: str | os.PathLike[str]) -> xr.Dataset:
    """Open a ``results.nc`` written by :func:`write_outputs` as an xarray Dataset.

    Parameters
    ----------
    path : path-like
        The ``results.nc`` file.

    Returns
    -------
    xarray.Dataset
        Its variables, coordinates and attributes, loaded into memory (the file is closed).
    """
    import xarray as xr

    return xr.load_dataset(path, engine="netcdf4")
