"""How the package compiles its kernels.

``kernel``: ``numba.njit(cache=True)``, for functions that allocate; ``kernel_inline`` the
same, inlined into the compiled functions that call it.
``leaf``: the same without numba's reference counting (``_nrt=False``), for the hot leaf
functions that never allocate: the control laws, the plant's derivative and RK4 step, the
actuator and patient models. In them, numba would otherwise increment and decrement the
reference count of every array argument on every call (atomic operations that cost more
than the physics: measured, a PD step went from 150 ns to a few ns). A leaf function that
tried to allocate would fail to compile, so the promise is checked, not trusted.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from numba import njit

# numba's stubs do not list the ``_nrt`` target option: the calls that pass it go through this
# alias of njit, typed loosely (the decorators it makes are then Any to the type checker)
_njit_any_options: Callable[..., Any] = njit

kernel = njit(cache=True)
# a kernel whose body numba inlines into its compiled callers (it is compiled on its own only
# when called from Python): each compiled function a caller calls is optimized once more,
# whole, inside the caller's module, so a cold start pays for every level of calls
kernel_inline = njit(cache=True, inline="always")


def _has_nrt_option() -> bool:
    # _nrt is a numba target option; keep working (with reference counting) if it goes away
    try:
        from numba.core.cpu import CPUTargetOptions

        return hasattr(CPUTargetOptions, "_nrt")
    except ImportError:  # pragma: no cover
        return False


if _has_nrt_option():
    # error_model="numpy": a division by zero gives inf/nan (which the trial loop stops on as a
    # non-finite state or torque) instead of a Python exception, which needs a check per division
    leaf = _njit_any_options(cache=True, _nrt=False, error_model="numpy")
    leaf_inline = _njit_any_options(cache=True, _nrt=False, error_model="numpy", inline="always")
else:  # pragma: no cover
    leaf = kernel
    leaf_inline = njit(cache=True, inline="always")


def is_cached(dispatcher: Any) -> bool:
    """Whether numba's cache holds a compiled version of ``dispatcher`` for its source as it is
    on disk, that is whether calling it loads code rather than compiling it. Asks the cache's
    own index, as numba does when it loads: an index written for another version of the source
    file counts as empty.

    Parameters
    ----------
    dispatcher : numba dispatcher
        A ``cache=True`` kernel (e.g. made by ``kernel`` or ``leaf``).

    Returns
    -------
    bool
        True when its cache index lists a compiled version; False when it does not, or when
        that cannot be told.
    """
    try:
        return bool(dispatcher._cache._cache_file._load_index())
    except Exception:  # numba's cache internals moved: say nothing is cached (a message, no more)
        return False
