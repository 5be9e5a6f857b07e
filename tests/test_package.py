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
    for name in rehab_ilc.__all__:
        assert getattr(rehab_ilc, name) is not None
    assert callable(rehab_ilc.simulate_batch)
