"""Code run as an unprivileged local user (``nobody``, uid 65534), for tests of attacks that any
user of the machine could make: a link swapped into a shared directory, a flood of packets at the
rig's port. The tests run as root; the attacker must not be.

The attacker's code is plain Python with the standard library only, run by an interpreter that
user can execute (the tests' own may live in root's home, which ``nobody`` cannot enter)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

NOBODY = 65534


def interpreter_for(uid: int = NOBODY) -> str | None:
    """A Python interpreter ``uid`` can execute: this one if it can, else the system's; None
    when there is none.

    Parameters
    ----------
    uid : int, optional
        The user (not root, not in root's groups); ``nobody`` by default.

    Returns
    -------
    str or None
        The interpreter's path: the first of this one, ``python3`` on the ``PATH``,
        ``/usr/bin/python3`` and ``/usr/local/bin/python3`` whose file, and every directory on
        its real path, others may execute; None when none may.
    """
    candidates = [sys.executable, shutil.which("python3"), "/usr/bin/python3", "/usr/local/bin/python3"]
    for path in candidates:
        if path and _executable_by(path, uid):
            return path
    return None


def _executable_by(path: str, uid: int) -> bool:
    """Whether ``uid`` (not root, not in root's groups) can execute ``path``: every directory
    on its real path searchable, and the file executable, by others."""
    real = os.path.realpath(path)
    if not os.path.isfile(real):
        return False
    parts = real.split(os.sep)
    for i in range(1, len(parts)):
        d = os.sep.join(parts[:i]) or os.sep
        st = os.stat(d)
        if not (st.st_mode & 0o001 or (st.st_uid == uid and st.st_mode & 0o100)):
            return False
    return bool(os.stat(real).st_mode & 0o001)


def reason_unavailable() -> str | None:
    """Why code cannot be run as ``nobody`` here (a reason for ``pytest.skip``), or None.

    Returns
    -------
    str or None
        The reason (this process is not root, or ``nobody`` can execute no Python interpreter);
        None when code can be run as ``nobody``.
    """
    if os.geteuid() != 0:
        return "needs root, to run the attacker as the unprivileged user nobody (uid 65534)"
    if interpreter_for(NOBODY) is None:
        return "no Python interpreter that the user nobody can execute"
    return None


# first in every piece of code run as nobody: the normal scheduler, whatever the starting
# process runs under (a test at a real-time priority), since another user's process has none
_NORMAL_SCHEDULING = "import os as _os; _os.sched_setscheduler(0, _os.SCHED_OTHER, _os.sched_param(0))\n"


def popen_as_nobody(code: str, **kw) -> subprocess.Popen:
    """Start ``code`` as the user ``nobody`` (group ``nogroup``, no supplementary groups), under
    the normal scheduler.

    Parameters
    ----------
    code : str
        Python source (standard library only), run with ``-I -c`` in ``/``.
    **kw
        Further keyword arguments of :class:`subprocess.Popen` (``stdout``, ``text``, ...).

    Returns
    -------
    subprocess.Popen
        The running process.

    Raises
    ------
    RuntimeError
        Code cannot be run as ``nobody`` here (:func:`reason_unavailable`).
    """
    python = interpreter_for(NOBODY)
    if python is None:
        raise RuntimeError(reason_unavailable() or "no interpreter for nobody")
    return subprocess.Popen(
        [python, "-I", "-c", _NORMAL_SCHEDULING + code], user=NOBODY, group=NOBODY, extra_groups=[], cwd="/", **kw
    )


def run_as_nobody(code: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run ``code`` as ``nobody``, under the normal scheduler, to its end (``check``: a failure
    of the attacker's code is the test's failure, not a silent pass).

    Parameters
    ----------
    code : str
        Python source (standard library only), run with ``-I -c`` in ``/``.
    timeout : float, optional
        The longest it may run (s).

    Returns
    -------
    subprocess.CompletedProcess
        The finished process, its output captured as text.

    Raises
    ------
    RuntimeError
        Code cannot be run as ``nobody`` here (:func:`reason_unavailable`).
    subprocess.CalledProcessError
        The code exited with a non-zero status.
    subprocess.TimeoutExpired
        It ran longer than ``timeout``.
    """
    python = interpreter_for(NOBODY)
    if python is None:
        raise RuntimeError(reason_unavailable() or "no interpreter for nobody")
    return subprocess.run(
        [python, "-I", "-c", _NORMAL_SCHEDULING + code],
        user=NOBODY,
        group=NOBODY,
        extra_groups=[],
        cwd="/",
        check=True,
        timeout=timeout,
        capture_output=True,
        text=True,
    )
