"""Shared fixtures; and a fresh numba cache for every test run.

numba's ``cache=True`` does not recompile a cached kernel when a function it calls in another
module changes, so a stale cache can run old code under new tests. Every run of the suite
compiles into a new, empty cache directory (``NUMBA_CACHE_DIR``, set before numba is first
imported; the processes the tests start inherit it), so the tests test the code on disk. Only ``REHAB_ILC_NUMBA_CACHE_DIR``, set on purpose by a run
that changes no compiled code between its test runs (``tools/mutation.py``), shares one cache.
"""

import atexit
import os
import shutil
import tempfile

if os.environ.get("REHAB_ILC_NUMBA_CACHE_DIR"):
    # a run that changes no compiled code shares one cache between its test runs (the mutation
    # run of tools/mutation.py, whose mutated modules define no kernel): set on purpose, kept
    os.environ["NUMBA_CACHE_DIR"] = os.environ["REHAB_ILC_NUMBA_CACHE_DIR"]
else:
    _CACHE = tempfile.mkdtemp(prefix="rehab_ilc-numba-cache-")
    os.environ["NUMBA_CACHE_DIR"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)

import numpy as np
import pytest

from rehab_ilc.models.arm import TwoLinkArm

PAPER_ARM = TwoLinkArm()
# a deliberately asymmetric arm so that swapped indices cannot hide
ODD_ARM = TwoLinkArm(masses=(1.6, 1.2), lengths=(0.33, 0.41), com=(0.14, 0.19), inertias=(0.021, 0.013), gravity=9.81)


@pytest.fixture(params=["paper", "odd"])
def arm(request):
    return PAPER_ARM if request.param == "paper" else ODD_ARM


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)
