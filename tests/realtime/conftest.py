"""Tests that run a session against the wall clock, a rig process or UDP sockets are marked
``realtime`` (``pytest -m "not realtime"`` leaves them out for a quick loop; CI runs them all)."""

import pytest

_REALTIME_MODULES = {
    "test_clock.py",
    "test_loop.py",
    "test_rig.py",
    "test_link.py",
    "test_recording.py",
    "test_daq.py",
    "test_conformance.py",
    "test_canopen.py",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in _REALTIME_MODULES:
            item.add_marker(pytest.mark.realtime)


@pytest.fixture(scope="module", autouse=True)
def _under_real_time_priority(request):
    """The real-time modules run at the real-time tests' priority (tests/conftest.py), but for
    test_clock.py, whose tests set and check the scheduling themselves."""
    if request.path.name not in _REALTIME_MODULES - {"test_clock.py"}:
        yield
        return
    request.getfixturevalue("realtime_priority_for_the_module")
    yield
