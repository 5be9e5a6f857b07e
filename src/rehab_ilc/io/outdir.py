"""Output directories that hold one complete result or nothing new: never files of two runs,
and never a directory rehab-ilc did not write.

:func:`atomic_output_dir` gives a command a temporary sibling of its ``--out`` directory
(``.<name>.tmp-<pid>-<random>``, in the same parent and so on the same file system) to write its
whole result into. When the command is done, every file in it is fsynced and the directory
is renamed into place, so ``--out`` appears complete or not at all.

Every output directory rehab-ilc writes carries a marker file, :data:`MARKER`
(``.rehab_ilc-output``, a line of JSON naming the writer). ``--overwrite`` replaces only a
directory that carries it: any other non-empty directory is refused, naming some of what is in
it, whoever runs the command (root included). ``--out`` that is a symbolic link is refused
(the link's target is never replaced or emptied; give the target itself), and so are the root,
the home and the current directory and any directory holding the current one, marker or not.
Links in the parent path are followed (``runs -> /data/runs`` is an ordinary place to write to);
the entry replaced is the last component itself, never what a link points at.

An old directory is replaced only after the new one is complete: on Linux both are swapped in
one step (``renameat2`` with ``RENAME_EXCHANGE``), elsewhere the old one is first renamed aside
(``.<name>.old-<pid>-<random>``) and the new one renamed in. What was swapped out is checked
once more before it is removed (a real directory with the marker, not a link put there while the
command ran); otherwise it is put back and the command refused, the new result kept beside it.
A process killed at any point leaves ``--out`` as it was or with the whole new result (on the
fallback, also possibly absent for a moment, its old contents then complete in
``.<name>.old-*``), plus possibly a leftover hidden sibling, which is not a result (the next run
into the same ``--out`` removes the temporaries that carry the marker of this host and whose
writer is dead).

:func:`check_output_dir` is the same refusal and a probe that the location can be written,
for a command to call before it starts any work; :func:`mark_output_dir` marks a directory a
command fills in place (a study, a tuning, a real-time recording); :func:`atomic_file` and
:func:`write_text_atomic` replace one file in place the same way (temporary file in the same
directory, fsync, :func:`os.replace`).
"""

from __future__ import annotations

import errno
import json
import os
import secrets
import shutil
import socket
import stat
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

MARKER = ".rehab_ilc-output"
"""The file that marks a directory as one rehab-ilc wrote (the only kind ``--overwrite`` replaces)."""

_SHOWN_ENTRIES = 5  # what a refusal lists of a foreign directory's contents


class OutputDirError(ValueError):
    """An output location cannot be used; the message names ``--out``."""


def _absolute(out) -> Path:
    """``out`` as an absolute path whose parent has its symlinks resolved and whose last
    component is kept as it is: the renames act on that entry (a link there is refused, never
    followed), in the real parent directory."""
    path = os.path.abspath(out)
    parent, name = os.path.split(path)
    if not name:  # the root
        return Path(path)
    return Path(os.path.realpath(parent)) / name


def write_marker(directory, what: str = "output") -> None:
    """Mark ``directory`` as written by rehab-ilc (:data:`MARKER`).

    The marker is one line of JSON (writer, release, ``what``, host), fsynced.

    Parameters
    ----------
    directory : path-like
        An existing directory; a marker already in it is overwritten.
    what : str, optional
        The command's kind of result (``simulate``, ``study``, ...).
    """
    from importlib.metadata import PackageNotFoundError, version

    try:
        release = version("rehab_ilc")
    except PackageNotFoundError:  # run from a source tree that was never installed
        release = None
    # the host: a writer's pid means something only on the machine it runs on (an output
    # directory on a shared disk can hold another machine's temporaries)
    mark = {"written_by": "rehab_ilc", "version": release, "what": what, "host": socket.gethostname()}
    text = json.dumps(mark) + "\n"
    with open(Path(directory) / MARKER, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def has_marker(directory) -> bool:
    """Whether ``directory`` is a real directory (not a link) holding rehab-ilc's marker: a
    regular file (not a link) whose JSON names rehab_ilc as its writer.

    Parameters
    ----------
    directory : path-like
        The directory to check; it need not exist.

    Returns
    -------
    bool
        True when it carries the marker; False otherwise, or when it or the marker cannot be
        read or parsed.
    """
    directory = Path(directory)
    try:
        if not stat.S_ISDIR(os.lstat(directory).st_mode):
            return False
        marker = directory / MARKER
        if not stat.S_ISREG(os.lstat(marker).st_mode):
            return False
        with open(marker, encoding="utf-8") as f:
            data = json.loads(f.read(4096))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("written_by") == "rehab_ilc"


def mark_output_dir(directory, what: str) -> None:
    """Create ``directory`` (and its parents) if absent and mark it as rehab-ilc's, for a
    command that fills its ``--out`` in place (a study, a tuning, a recording).

    Parameters
    ----------
    directory : path-like
        The output directory; a marker already in it is left as it is.
    what : str
        The command's kind of result, written into the marker (:func:`write_marker`).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if not has_marker(directory):
        write_marker(directory, what)


def refuse_link(out) -> Path:
    """Refuse an ``--out`` that is a symbolic link (:class:`OutputDirError`); return it as the
    absolute path the renames act on (its parent's links resolved, its last component kept).

    Parameters
    ----------
    out : path-like
        The ``--out`` location.

    Returns
    -------
    pathlib.Path
        The absolute path of ``out``.

    Raises
    ------
    OutputDirError
        ``out`` is a symbolic link.
    """
    real = _absolute(out)
    if real.is_symlink():
        raise OutputDirError(
            f"--out: must not be a symbolic link (its target is never written into or replaced), got {out} "
            f"-> {os.readlink(real)}; give the directory itself"
        )
    return real


def _listing(directory: Path) -> str:
    try:
        names = sorted(os.listdir(directory))
    except OSError:
        return "(cannot be listed)"
    shown = ", ".join(names[:_SHOWN_ENTRIES])
    return shown + (f" and {len(names) - _SHOWN_ENTRIES} more" if len(names) > _SHOWN_ENTRIES else "")


def _probe(directory: Path, out) -> None:
    """Create and remove a directory in ``directory``: permissions alone do not tell (a
    read-only mount, ``/proc``, a process with privileges that the file system refuses)."""
    try:
        probe = directory / f".rehab_ilc-probe-{secrets.token_hex(4)}"
        os.mkdir(probe)
        os.rmdir(probe)
    except OSError as err:
        raise OutputDirError(
            f"--out: must be in a directory this process can write to, got {out} "
            f"(cannot create a directory in {directory}: {err.strerror or err})"
        ) from None


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_output_dir(out, overwrite: bool = False, can_overwrite: bool = True) -> Path:
    """Refuse an output location before any work starts; return it as a :class:`Path`.

    Its parent, or the nearest existing ancestor, and ``out`` itself if it exists, must accept
    a new directory: that is tried, not guessed from permissions.

    Parameters
    ----------
    out : path-like
        The ``--out`` location: absent (it and its missing parents are created when the result
        is written), an empty directory (or one holding only the marker), or a non-empty one
        rehab-ilc wrote, with ``overwrite``.
    overwrite : bool, optional
        Accept a non-empty directory that carries :data:`MARKER`, to be replaced whole (never
        the current, home or root directory or one holding the current one).
    can_overwrite : bool, optional
        False for a command that offers no ``--overwrite``: a non-empty directory is then
        refused whatever ``overwrite`` says, and the message does not suggest it.

    Returns
    -------
    pathlib.Path
        ``out`` as a :class:`Path` (as given, not made absolute).

    Raises
    ------
    OutputDirError
        The location cannot be used (a link, a file, unreadable, not empty, not rehab-ilc's,
        not writable); one line naming ``--out``.
    """
    shown = out
    out = Path(out)
    real = refuse_link(out)
    if real.exists():
        if not real.is_dir():
            raise OutputDirError(f"--out: must be a directory, got {shown}, which is a file")
        try:
            with os.scandir(real) as it:  # a directory holding only the marker is an empty result
                empty = all(e.name == MARKER for e in it)
        except OSError as err:
            raise OutputDirError(
                f"--out: must be a directory this process can read, got {shown} ({err.strerror or err})"
            ) from None
        if not empty and not (overwrite and can_overwrite):
            hint = "; pass --overwrite to replace it whole" if can_overwrite else ""
            raise OutputDirError(f"--out: must be a new or empty directory{hint}, got {shown}, which is not empty")
        if not empty:
            # replacing whole removes everything in it: never the directory one works in (or
            # one that holds it), the home directory or the root, a slip of `--out .`
            cwd = Path(os.path.realpath(os.getcwd()))
            home = Path(os.path.realpath(os.path.expanduser("~")))
            if real == cwd or real in cwd.parents or real == home or real == real.parent:
                raise OutputDirError(
                    f"--out: --overwrite replaces a result directory whole, so it must not be the "
                    f"current, home or root directory or one holding the current one, got {shown}"
                )
            # only what rehab-ilc wrote: a directory of anything else is never emptied, whoever
            # runs this (root can write everywhere; the marker, not permissions, decides)
            if not has_marker(real):
                raise OutputDirError(
                    f"--out: --overwrite replaces only a directory rehab-ilc wrote (it holds {MARKER}), got "
                    f"{shown}, which holds {_listing(real)}; give a new directory"
                )
        _probe(real, shown)  # written into (a recording), or emptied when it is replaced
    parent = _nearest_existing(real.parent)
    if not parent.is_dir():
        raise OutputDirError(f"--out: must be inside a directory, got {shown} ({parent} is a file)")
    _probe(parent, shown)
    return out


def _fsync_path(path: Path, directory: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        if directory:  # directories cannot be opened on some systems (Windows): nothing to sync there
            return
        raise
    try:
        os.fsync(fd)
    except OSError:
        if not directory:
            raise
    finally:
        os.close(fd)


def fsync_tree(root) -> None:
    """fsync every file and directory under ``root`` (and ``root``): on disk, not only in the
    page cache, before a rename makes them the result.

    Parameters
    ----------
    root : path-like
        The directory tree to sync; symbolic links in it are not followed.
    """
    root = Path(root)
    for dirpath, _dirnames, filenames in os.walk(root):
        for name in filenames:
            p = Path(dirpath) / name
            if not p.is_symlink():
                _fsync_path(p)
        _fsync_path(Path(dirpath), directory=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap ``a`` and ``b`` in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where
    the system or the file system cannot, so that the caller falls back to two renames."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint)
    renameat2.restype = ctypes.c_int
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP, getattr(errno, "ENOTSUP", errno.EOPNOTSUPP)):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _sibling(real: Path, kind: str) -> Path:
    # the writer's pid in the name: a later run can tell a dead writer's leftover from a live one's
    return real.parent / f".{real.name}.{kind}-{os.getpid()}-{secrets.token_hex(4)}"


def _remove_dead_leftovers(real: Path) -> None:
    """Remove the temporary siblings (``.<name>.tmp-<pid>-*``) that writers killed before they
    finished left beside ``real``: never a result (those are renamed into place whole), never
    one whose writer still runs, and never one without the marker (not ours, whatever its name) or
    whose marker another host wrote (its writer's pid is that host's: it may be running there)."""
    prefix = f".{real.name}.tmp-"
    try:
        entries = list(os.scandir(real.parent))
    except OSError:
        return
    for e in entries:
        if not e.name.startswith(prefix):
            continue
        pid = e.name[len(prefix) :].split("-", 1)[0]
        if not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
            continue  # its writer is alive (or the pid was reused: left alone, harmless)
        except ProcessLookupError:
            pass
        except OSError:
            continue  # alive, another user's
        if has_marker(e.path) and _marker_host(e.path) == socket.gethostname():
            shutil.rmtree(e.path, ignore_errors=True)


def _marker_host(directory) -> str | None:
    """The host that wrote ``directory``'s marker (None when it does not say)."""
    try:
        with open(Path(directory) / MARKER, encoding="utf-8") as f:
            host = json.loads(f.read(4096)).get("host")
    except (OSError, ValueError, AttributeError):
        return None
    return host if isinstance(host, str) else None


def _commit(tmp: Path, real: Path, shown, overwrite: bool) -> None:
    """Put the complete ``tmp`` where ``real`` is: renamed over an absent or empty directory,
    or, with ``overwrite``, swapped with the old one, which is removed afterwards."""
    parent = real.parent
    try:
        os.rename(tmp, real)  # atomic onto an absent path or an empty directory
    except OSError as err:
        if err.errno not in (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR):  # ENOTDIR: a link or file there
            raise
        if not overwrite and not _only_marker(real):  # filled meanwhile: keep the new result where it is
            raise OutputDirError(
                f"--out: must be a new or empty directory; pass --overwrite to replace it whole, got "
                f"{shown}, which was filled while this ran (the new result is in {tmp})"
            ) from None
        if not has_marker(real):  # replaced by something else (a link, a foreign directory) meanwhile
            raise _not_ours(shown, tmp) from None
        if _exchange(tmp, real):
            old = tmp
            if not has_marker(old):  # what was swapped out in that instant is not ours: put it back
                _exchange(tmp, real)
                raise _not_ours(shown, tmp) from None
        else:
            old = _sibling(real, "old")
            os.rename(real, old)
            if not has_marker(old):
                os.rename(old, real)
                raise _not_ours(shown, tmp) from None
            os.rename(tmp, real)
        _fsync_path(parent, directory=True)
        shutil.rmtree(old, ignore_errors=True)
    _fsync_path(parent, directory=True)


def _only_marker(directory: Path) -> bool:
    """An empty result: a directory rehab-ilc made and marked, with nothing else in it yet."""
    try:
        return has_marker(directory) and os.listdir(directory) == [MARKER]
    except OSError:
        return False


def _not_ours(shown, tmp: Path) -> OutputDirError:
    return OutputDirError(
        f"--out: --overwrite replaces only a directory rehab-ilc wrote, and {shown} was replaced by another "
        f"while this ran; it was left alone (the new result is in {tmp})"
    )


@contextmanager
def atomic_output_dir(out, overwrite: bool = False) -> Iterator[Path]:
    """``with atomic_output_dir(out, overwrite) as tmp: write everything into tmp``.

    On a normal exit the files in ``tmp`` are fsynced and ``tmp`` becomes ``out`` (see the
    module docstring for how an existing ``out`` is replaced); on an exception ``tmp`` is
    removed and ``out`` is left as it was.

    Parameters
    ----------
    out : path-like
        The ``--out`` directory the result becomes.
    overwrite : bool, optional
        Replace an existing non-empty ``out`` that rehab-ilc wrote (:data:`MARKER`), after the
        new result is complete.

    Yields
    ------
    pathlib.Path
        The temporary, marked sibling directory (``.<name>.tmp-<pid>-<random>``) to write the
        whole result into.

    Raises
    ------
    OutputDirError
        Refuses as :func:`check_output_dir` does, before yielding; or, on exit, ``out`` was
        filled or replaced by something not rehab-ilc's while the command ran (the new result
        is then kept in ``tmp``).
    """
    check_output_dir(out, overwrite)
    real = _absolute(out)
    real.parent.mkdir(parents=True, exist_ok=True)
    _remove_dead_leftovers(real)
    while True:
        tmp = _sibling(real, "tmp")
        try:
            os.mkdir(tmp)  # not tempfile.mkdtemp: the result gets the usual mode (umask), not 0700
            break
        except FileExistsError:
            continue
    try:
        write_marker(tmp)  # first: a leftover of this run is recognisably ours, and so is the result
        yield tmp
        fsync_tree(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _commit(tmp, real, out, overwrite)


@contextmanager
def atomic_file(path) -> Iterator[Path]:
    """``with atomic_file(path) as tmp: write tmp``: on a normal exit ``tmp`` is fsynced and
    replaces ``path`` in one step (:func:`os.replace`), so ``path`` is the old file or the
    whole new one, never a part; on an exception ``tmp`` is removed.

    Parameters
    ----------
    path : path-like
        The file to replace (or create); its directory must exist.

    Yields
    ------
    pathlib.Path
        The temporary file to write, ``.<name>.tmp-<random>`` in the same directory (not yet
        created).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{secrets.token_hex(4)}")
    try:
        yield tmp
        _fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise
    _fsync_path(path.parent, directory=True)


def write_text_atomic(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` through :func:`atomic_file`.

    Parameters
    ----------
    path : path-like
        The file to replace (or create).
    text : str
        Its whole new contents.
    """
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
