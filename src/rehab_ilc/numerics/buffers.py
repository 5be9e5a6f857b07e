"""Whole-array fills and copies for the compiled code, as plain loops.

numba compiles each slice assignment (``a[:] = b``) through its generic setitem, separately
for every combination of array types, at about a second each: a cold start paid for a
dozen of them. These loops compile in a fraction of that and run as fast.
"""

from __future__ import annotations

from .jit import leaf


@leaf
def fill_1d(a, value):
    """``a[:] = value`` for a 1-D array.

    Parameters
    ----------
    a : numpy.ndarray
        (n,) array, filled in place.
    value : float
        The value every element receives.
    """
    for i in range(a.shape[0]):
        a[i] = value


@leaf
def fill_2d(a, value):
    """``a[:] = value`` for a 2-D array.

    Parameters
    ----------
    a : numpy.ndarray
        (n, m) array, filled in place.
    value : float
        The value every element receives.
    """
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            a[i, j] = value


@leaf
def copy_1d(src, dst):
    """``dst[:] = src`` for 1-D arrays of one length.

    Parameters
    ----------
    src : numpy.ndarray
        (n,) array copied from.
    dst : numpy.ndarray
        (n,) array copied into.
    """
    for i in range(src.shape[0]):
        dst[i] = src[i]


@leaf
def copy_2d(src, dst):
    """``dst[:] = src`` for 2-D arrays of one shape.

    Parameters
    ----------
    src : numpy.ndarray
        (n, m) array copied from.
    dst : numpy.ndarray
        (n, m) array copied into.
    """
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            dst[i, j] = src[i, j]


@leaf
def copy_rows(src, first, count, dst, at):
    """``dst[at:at + count] = src[first:first + count]`` for 2-D arrays of as many columns
    (the rows may overlap only with ``at <= first``: each row is read before it is written).

    Parameters
    ----------
    src : numpy.ndarray
        (n, m) array copied from.
    first : int
        The first row of ``src`` copied.
    count : int
        The number of rows copied.
    dst : numpy.ndarray
        (n', m) array copied into (may be ``src`` itself).
    at : int
        The row of ``dst`` that receives row ``first``.
    """
    for r in range(count):
        for j in range(src.shape[1]):
            dst[at + r, j] = src[first + r, j]
