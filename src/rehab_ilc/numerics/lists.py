"""numba typed lists made by cached kernels.

``numba.typed.List(items)`` called from Python compiles the list's own methods (its
constructor, ``append``) for the item type in every new process, uncached: for the batch's
six tables of named tuples, about 10 s in each process that runs a batch (each worker of a
study, each ``rig run``), on a warm cache. The same list built inside a ``cache=True`` kernel
is compiled once into the cache and loaded afterwards, in milliseconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from numba import typed

from .jit import kernel


@kernel
def _list_of(first):
    out = typed.List()
    out.append(first)
    return out


@kernel
def _append(out, item):
    out.append(item)


def typed_list(items: Sequence[Any]) -> typed.List:
    """A ``numba.typed.List`` of ``items``, all of one numba type, built by cached kernels.

    Parameters
    ----------
    items : sequence
        At least one item; every item of the same numba type (e.g. one named tuple of arrays).

    Returns
    -------
    numba.typed.List
        The items in order, of the type ``numba.typed.List(items)`` would have.

    Raises
    ------
    ValueError
        ``items`` is empty (an empty list has no item type).
    """
    if not items:
        raise ValueError("typed_list: at least one item is needed (an empty list has no item type)")
    out = _list_of(items[0])
    for item in items[1:]:
        _append(out, item)
    return out
