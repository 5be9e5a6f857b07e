"""rehab_ilc: learning control of rehabilitation robots.

PID-type iterative learning control and the adaptive iterative-learning law of
Wang & Song (2019), eq. 5 (after Tayebi 2004), on a 2-DOF arm, simulated with a
discrete-time controller and fixed-step RK4.

Quick use::

    import rehab_ilc
    cfg = rehab_ilc.load_config(preset="paper").replace(**{"simulation.iterations": 10})
    result = rehab_ilc.simulate(cfg)
    result.metrics.max_error       # xarray: trial k x joint, rad
    result.plot("fig5_angles")     # a matplotlib Figure

Submodules load on first use so that ``import rehab_ilc`` stays light.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "TwoLinkArm": "rehab_ilc.models.arm",
    "Trajectory": "rehab_ilc.trajectories",
    "load_config": "rehab_ilc.io.config",
    "Config": "rehab_ilc.io.config",
    "ConfigError": "rehab_ilc.io.config",
    "simulate": "rehab_ilc.simulation.session",
    "simulate_batch": "rehab_ilc.simulation.batch",
    "BatchResult": "rehab_ilc.simulation.batch",
    "SessionResult": "rehab_ilc.simulation.result",
    "write_outputs": "rehab_ilc.io.results",
    "open_results": "rehab_ilc.io.results",
    "check_stability": "rehab_ilc.control.stability",
    "StabilityError": "rehab_ilc.control.stability",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rehab_ilc' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_EXPORTS))
