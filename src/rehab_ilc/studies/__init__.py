"""Studies: many sessions, compared or swept, on one machine or a Dask cluster.

- :mod:`~rehab_ilc.studies.compare`: the ablation of the robust variants and controllers compared
  (``rehab-ilc ablation``, ``rehab-ilc compare``), and encoders against IMUs (``rehab-ilc sensors``);
- :mod:`~rehab_ilc.studies.spec`: study and tuning files (``STUDY.toml``, ``TUNE.toml``), the
  population they sample and the member configs they make;
- :mod:`~rehab_ilc.studies.run`: a study's members in chunks on a Dask cluster, into a run store
  that survives a crash (:mod:`~rehab_ilc.studies.store`);
- :mod:`~rehab_ilc.studies.tune`: gain tuning with Optuna over a population;
- :mod:`~rehab_ilc.studies.report`: the self-contained HTML report of a study or a tuning.
"""

from .compare import (
    ABLATION_VARIANTS,
    ablation,
    ablation_configs,
    compare,
    compare_sensors,
    write_ablation,
    write_compare,
    write_sensors,
)

__all__ = [
    "ABLATION_VARIANTS",
    "ablation",
    "ablation_configs",
    "compare",
    "compare_sensors",
    "write_ablation",
    "write_compare",
    "write_sensors",
]
