"""Typed lists built by cached kernels: the same list numba's own constructor makes, and in a
second process loaded from numba's cache rather than compiled."""

import os
import subprocess
import sys
from collections import namedtuple

import numpy as np
import pytest
from numba import typed

from rehab_ilc.numerics.lists import typed_list

Row = namedtuple("Row", "a b c")


def test_typed_list_is_numbas_list_of_the_items():
    items = [Row(np.arange(3.0) * i, np.zeros((2, 2)), float(i)) for i in range(4)]
    got, want = typed_list(items), typed.List(items)
    assert got._list_type == want._list_type
    assert len(got) == 4
    for g, w in zip(got, items, strict=True):
        assert np.array_equal(g.a, w.a) and g.c == w.c


def test_an_empty_list_is_refused():
    with pytest.raises(ValueError, match="at least one item"):
        typed_list([])


# the item type lives in a module, as the package's tables do (a type of __main__ has no
# place numba's cache can find it by)
_ROWS = """
from collections import namedtuple
Row = namedtuple("Row", "a b c")
"""
_PROBE = """
import numpy as np
from rows import Row
from rehab_ilc.numerics.lists import _append, _list_of, typed_list
typed_list([Row(np.ones(3), np.zeros((2, 2)), 1.0), Row(np.ones(3), np.zeros((2, 2)), 2.0)])
print(*(sum(sum(getattr(d.stats, s).values()) for d in (_list_of, _append)) for s in ("cache_misses", "cache_hits")))
"""


def test_a_second_process_loads_the_list_kernels_from_the_cache(tmp_path):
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
