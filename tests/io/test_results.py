"""results.nc: the file netCDF4 writes directly is the one xarray would write, read back the same."""

import numpy as np
import pytest
import xarray as xr

from rehab_ilc.io.config import load_config
from rehab_ilc.io.results import open_results, write_netcdf
from rehab_ilc.simulation.datasets import session_dataset
from rehab_ilc.simulation.session import simulate


@pytest.mark.parametrize(
    "preset, overrides, unset",
    [
        ("paper", ["simulation.iterations=2"], []),
        ("impedance", ["simulation.iterations=3", "simulation.keep_trials='ends'"], []),
        ("impedance-pam", ["simulation.iterations=2", "simulation.keep_trials='none'"], []),
        ("robust", ["simulation.iterations=2", "simulation.max_error=1e-4"], ["controller.q_filter_cutoff"]),
    ],
)
def test_direct_netcdf_reads_back_as_the_xarray_file(tmp_path, preset, overrides, unset):
    """Every variable, coordinate, unit and attribute, for a session with kept trials, with a
    patient, with muscles, with no trial kept (a dimension of length 0) and with a diverged one."""
    result = simulate(load_config(preset=preset, overrides=overrides, unset=unset))
    session_dataset(result).to_netcdf(tmp_path / "xarray.nc", engine="netcdf4")
    write_netcdf(result, tmp_path / "direct.nc")
    via_xarray, direct = open_results(tmp_path / "xarray.nc"), open_results(tmp_path / "direct.nc")
    xr.testing.assert_identical(direct, via_xarray)
    for name in via_xarray.variables:
        assert direct[name].dtype == via_xarray[name].dtype, name
    # and both are the result itself
    xr.testing.assert_identical(direct, session_dataset(result))


def test_direct_netcdf_keeps_nan_rows_of_a_cut_trial(tmp_path):
    result = simulate(
        load_config(
            preset="robust",
            overrides=["simulation.iterations=2", "simulation.max_error=1e-4"],
            unset=["controller.q_filter_cutoff"],
        )
    )
    assert result.diverged
    write_netcdf(result, tmp_path / "r.nc")
    ds = open_results(tmp_path / "r.nc")
    assert np.isnan(ds["q"].values).any() and ds.attrs["diverged"] == 1
