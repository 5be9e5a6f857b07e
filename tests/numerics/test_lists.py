"""Typed lists built by cached kernels: the same list numba's own constructor makes, and in a
second process loaded from numba's cache rather than compiled.

Both run in processes of their own with a cache of their own: numba's cache index of a kernel
pickles the types of every version compiled, so a version for a type of a test module would
break every later process that loads the suite's cache and cannot import that module."""

import os
import subprocess
import sys

import pytest

from rehab_ilc.numerics.lists import typed_list

# the item type lives in a module, as the package's tables do (a type of __main__ has no
# place numba's cache can find it by)
_ROWS = """
from collections import namedtuple
Row = namedtuple("Row", "a b c")
"""
_PROBE = """
import numpy as np
from numba import typed
from rows import Row
from rehab_ilc.numerics.lists import _append, _list_of, typed_list
items = [Row(np.arange(3.0) * i, np.zeros((2, 2)), float(i)) for i in range(4)]
got = typed_list(items)
assert got._list_type == typed.List(items)._list_type and len(got) == 4
assert all(np.array_equal(g.a, w.a) and g.c == w.c for g, w in zip(got, items))
print(*(sum(sum(getattr(d.stats, s).values()) for d in (_list_of, _append)) for s in ("cache_misses", "cache_hits")))
"""


def test_an_empty_list_is_refused():
    with pytest.raises(ValueError, match="at least one item"):
        typed_list([])


def test_the_list_is_numbas_and_a_second_process_loads_its_kernels_from_the_cache(tmp_path):
    (tmp_path / "rows.py").write_text(_ROWS)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(tmp_path)}
    runs = [
        subprocess.run(
            [sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, check=True
        ).stdout.split()
        for _ in range(2)
    ]
    assert runs[0] == ["2", "0"]  # the first process compiles both kernels for the item type
    assert runs[1] == ["0", "2"]  # the second loads both
