"""The package's surface: a light import, lazy exports that resolve."""

import subprocess
import sys

import rehab_ilc


def test_import_is_light():
    """import rehab_ilc loads none of the heavy parts (numba, xarray, matplotlib, scipy)."""
    code = "import sys, rehab_ilc; print(sorted(m for m in ('numba', 'xarray', 'matplotlib', 'scipy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


def test_lazy_exports_resolve():
    """Each name of __all__ is the object of that name in the submodule that defines it (not a
    stand-in, nor another object under that name), kept in the package once looked up."""
    import importlib

    for name in rehab_ilc.__all__:
        obj = getattr(rehab_ilc, name)
        assert obj.__name__ == name and obj.__module__.startswith("rehab_ilc."), (name, obj)
        assert getattr(importlib.import_module(obj.__module__), name) is obj, name
        assert vars(rehab_ilc)[name] is obj, name
    assert callable(rehab_ilc.simulate_batch)


def test_the_suite_compiles_into_a_fresh_numba_cache():
    """The kernels this run tests were compiled from the code on disk, not loaded from a cache
    an older version of it left (tests/conftest.py)."""
    import os
    import tempfile

    import numba

    cache = os.environ["NUMBA_CACHE_DIR"]
    assert numba.config.CACHE_DIR == cache
    assert os.path.dirname(cache) == tempfile.gettempdir() and os.path.basename(cache).startswith(
        "rehab_ilc-numba-cache-"
    )
