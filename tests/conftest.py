"""Shared fixtures; and a fresh numba cache for every test run.

numba's ``cache=True`` does not recompile a cached kernel when a function it calls in another
module changes, so a stale cache can run old code under new tests. Every run of the suite
compiles into a new, empty cache directory (``NUMBA_CACHE_DIR``, set before numba is first
imported; the processes the tests start inherit it), so the tests test the code on disk. Only ``REHAB_ILC_NUMBA_CACHE_DIR``, set on purpose by a run
that changes no compiled code between its test runs (``tools/mutation.py``), shares one cache.

The suite runs on two pytest-xdist workers (``-n 2`` in pyproject's ``addopts``; ``-n 0`` runs
it in one process). The tests that run against the wall clock or a rig process (marked
``realtime``) run one at a time on one worker, so that two sessions never compete for the CPU
with each other; every other file's tests stay together on one worker, so that its module
fixtures are made once and the kernels its tests compile are compiled by one worker, not by
both at once.
"""

import atexit
import os
import shutil
import tempfile

if os.environ.get("REHAB_ILC_NUMBA_CACHE_DIR"):
    # a run that changes no compiled code shares one cache between its test runs (the mutation
    # run of tools/mutation.py, whose mutated modules define no kernel): set on purpose, kept
    os.environ["NUMBA_CACHE_DIR"] = os.environ["REHAB_ILC_NUMBA_CACHE_DIR"]
elif os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get("_REHAB_ILC_RUN_NUMBA_CACHE"):
    # a worker of a parallel run (pytest-xdist): the run's one cache, which the controlling
    # process made (and removes), so that a kernel one worker compiled the other loads
    os.environ["NUMBA_CACHE_DIR"] = os.environ["_REHAB_ILC_RUN_NUMBA_CACHE"]
else:
    _CACHE = tempfile.mkdtemp(prefix="rehab_ilc-numba-cache-")
    os.environ["NUMBA_CACHE_DIR"] = os.environ["_REHAB_ILC_RUN_NUMBA_CACHE"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)

import numpy as np
import pytest


def _one_compile_per_kernel_across_workers(lock_dir: str) -> None:
    """Both workers of a parallel run start on files that compile the same kernels (a preset's
    trial, its batch) at once, and numba's cache only helps a worker whose compile starts after
    the other's ended. Each outermost compile of a dispatcher here takes a file lock named by
    the function and its signature: a worker that finds the lock held waits, then loads what the
    other compiled from the run's cache. Only the outermost compile of a process locks (one lock
    held at a time: no deadlock); different kernels still compile side by side."""
    import fcntl
    import hashlib
    import threading

    from numba.core.dispatcher import Dispatcher

    os.makedirs(lock_dir, exist_ok=True)
    compile_ = Dispatcher.compile
    depth = threading.local()

    def compile(self, sig):
        if getattr(depth, "n", 0):
            return compile_(self, sig)
        key = f"{self.py_func.__module__}.{self.py_func.__qualname__}{sig}"
        path = os.path.join(lock_dir, hashlib.sha1(key.encode()).hexdigest())
        depth.n = 1
        try:
            with open(path, "a") as f:
                fcntl.flock(f, fcntl.LOCK_EX)
                try:
                    return compile_(self, sig)
                finally:
                    fcntl.flock(f, fcntl.LOCK_UN)
        finally:
            depth.n = 0

    Dispatcher.compile = compile


if os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get("NUMBA_CACHE_DIR"):
    _one_compile_per_kernel_across_workers(os.path.join(os.environ["NUMBA_CACHE_DIR"], "compile-locks"))

from rehab_ilc.models.arm import TwoLinkArm
from rehab_ilc.realtime.clock import may_take_priority, realtime_priority

PAPER_ARM = TwoLinkArm()
# a deliberately asymmetric arm so that swapped indices cannot hide
ODD_ARM = TwoLinkArm(masses=(1.6, 1.2), lengths=(0.33, 0.41), com=(0.14, 0.19), inertias=(0.021, 0.013), gravity=9.81)


@pytest.fixture(params=["paper", "odd"])
def arm(request):
    return PAPER_ARM if request.param == "paper" else ODD_ARM


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


@pytest.hookimpl(trylast=True)  # after the subdirectories' hooks have marked their realtime tests
def pytest_collection_modifyitems(config, items):
    root = config.rootpath
    for item in items:
        group = (
            "realtime"
            if item.get_closest_marker("realtime")
            else item.nodeid
            if item.get_closest_marker("spread")
            else str(item.path.relative_to(root))
        )
        item.add_marker(pytest.mark.xdist_group(group))


# the priority the real-time tests run at where this process may take one (root, as in CI)
TEST_PRIORITY = 10


@pytest.fixture(scope="module")
def realtime_priority_for_the_module():
    """The module's tests, and every process they start (a rig, ``rig run``), under SCHED_FIFO
    at :data:`TEST_PRIORITY` where this process may take it: what the docs advise for a real
    rig, and what keeps the other worker's load (a compile, a batch) from making a session's
    cycles late. The code run as another user resets itself to the normal scheduler
    (:mod:`rehab_ilc.testing.unprivileged`). Elsewhere the tests run as they are."""
    if not may_take_priority(TEST_PRIORITY):
        yield
        return
    with realtime_priority(TEST_PRIORITY):
        yield
