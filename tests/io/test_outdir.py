"""Output directories: complete or as they were, never a mix; refused before any work when
they cannot be used."""

import os
import stat

import pytest

from rehab_ilc.io import outdir
from rehab_ilc.io.outdir import OutputDirError, atomic_file, atomic_output_dir, check_output_dir, write_text_atomic


def _tree(root):
    """``{relative path: bytes}`` of every file under ``root``."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _siblings(path):
    return sorted(p.name for p in path.parent.iterdir() if p.name != path.name)


def test_a_new_directory_appears_complete_with_the_usual_mode(tmp_path):
    out = tmp_path / "a" / "b" / "run"  # missing parents are created
    with atomic_output_dir(out) as tmp:
        assert tmp.parent == out.parent and tmp.name.startswith(".run.tmp-")
        (tmp / "x.txt").write_text("x")
        (tmp / "sub").mkdir()
        (tmp / "sub" / "y.txt").write_text("y")
        assert not out.exists()  # nothing at OUT until the end
    assert _tree(out) == {"x.txt": b"x", "sub/y.txt": b"y"}
    assert _siblings(out) == []  # no temporary left
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o777 & ~umask  # not mkdtemp's 0700


def test_an_empty_directory_is_used_without_overwrite(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    with atomic_output_dir(out) as tmp:
        (tmp / "x.txt").write_text("x")
    assert _tree(out) == {"x.txt": b"x"}


def test_a_non_empty_directory_is_refused_and_left_alone(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(OutputDirError) as info:
        check_output_dir(out)
    msg = str(info.value)
    assert msg.startswith("--out: ") and "--overwrite" in msg and str(out) in msg and "\n" not in msg
    with pytest.raises(OutputDirError):
        with atomic_output_dir(out):
            pytest.fail("a refused directory must not be offered for writing")
    assert _tree(out) == {"old.txt": b"old"} and _siblings(out) == []
    # a command without --overwrite (a recording) is not told to pass it
    with pytest.raises(OutputDirError) as info:
        check_output_dir(out, can_overwrite=False)
    assert "--overwrite" not in str(info.value)
    with pytest.raises(OutputDirError):
        check_output_dir(out, overwrite=True, can_overwrite=False)


@pytest.mark.parametrize("exchange", [True, False], ids=["exchange", "rename-aside"])
def test_overwrite_replaces_the_old_directory_whole(tmp_path, monkeypatch, exchange):
    if not exchange:  # where renameat2 is not available: rename the old one aside first
        monkeypatch.setattr(outdir, "_exchange", lambda a, b: False)
    out = tmp_path / "run"
    out.mkdir()
    (out / "old.txt").write_text("old")
    (out / "figs").mkdir()
    (out / "figs" / "f.png").write_bytes(b"png")
    with atomic_output_dir(out, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
        assert _tree(out) == {"old.txt": b"old", "figs/f.png": b"png"}  # intact until the new one is complete
    assert _tree(out) == {"new.txt": b"new"}
    assert _siblings(out) == []


def test_a_failure_while_writing_leaves_the_old_directory_and_no_temporary(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(RuntimeError, match="disk on fire"):
        with atomic_output_dir(out, overwrite=True) as tmp:
            (tmp / "half.txt").write_text("half")
            raise RuntimeError("disk on fire")
    assert _tree(out) == {"old.txt": b"old"} and _siblings(out) == []


def test_a_directory_filled_meanwhile_is_not_written_over(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(OutputDirError, match="filled while this ran") as info:
        with atomic_output_dir(out) as tmp:
            (tmp / "mine.txt").write_text("mine")
            out.mkdir()
            (out / "theirs.txt").write_text("theirs")
    assert _tree(out) == {"theirs.txt": b"theirs"}
    kept = [p for p in tmp_path.iterdir() if p.name.startswith(".run.tmp-")]
    assert len(kept) == 1 and str(kept[0]) in str(info.value) and _tree(kept[0]) == {"mine.txt": b"mine"}


def test_a_symlink_to_a_directory_replaces_its_target(tmp_path):
    real = tmp_path / "real"
    real.mkdir()
    (real / "old.txt").write_text("old")
    link = tmp_path / "link"
    link.symlink_to(real)
    with atomic_output_dir(link, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert link.is_symlink() and _tree(real) == {"new.txt": b"new"}


@pytest.mark.parametrize("where", ["proc", "under_a_file", "a_file"])
def test_unusable_locations_are_refused_naming_out(tmp_path, where):
    (tmp_path / "f").write_text("f")
    out = {"proc": "/proc/rehab_ilc_out", "under_a_file": tmp_path / "f" / "x", "a_file": tmp_path / "f"}[where]
    with pytest.raises(OutputDirError) as info:
        check_output_dir(out)
    msg = str(info.value)
    assert msg.startswith("--out: ") and str(out) in msg and "\n" not in msg


@pytest.mark.skipif(os.geteuid() == 0, reason="permissions do not stop root")
def test_a_read_only_parent_is_refused(tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        with pytest.raises(OutputDirError, match="--out: must be in a directory this process can write to"):
            check_output_dir(parent / "new" / "run")
    finally:
        parent.chmod(0o755)


def test_check_leaves_nothing_behind(tmp_path):
    out = tmp_path / "a" / "run"
    assert check_output_dir(out) == out
    assert list(tmp_path.iterdir()) == []  # parents are created when the result is written, not when checked


def test_atomic_file_is_the_old_file_or_the_whole_new_one(tmp_path):
    path = tmp_path / "summary.json"
    path.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_file(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]
    with atomic_file(path) as tmp:
        tmp.write_text("new")
        assert path.read_text() == "old"
    assert path.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]
    write_text_atomic(path, "newer")
    assert path.read_text() == "newer"


def test_overwrite_never_replaces_the_working_directory_or_what_holds_it(tmp_path, monkeypatch):
    work = tmp_path / "project" / "src"
    work.mkdir(parents=True)
    (work / "code.py").write_text("precious")
    monkeypatch.chdir(work)
    for out in (".", "..", str(work)):
        with pytest.raises(OutputDirError, match="--out: --overwrite replaces a result directory whole"):
            check_output_dir(out, overwrite=True)
    assert (work / "code.py").read_text() == "precious"


def test_a_read_only_file_system_is_refused(tmp_path, monkeypatch):
    """As a read-only mount answers (permissions do not tell: root may pass them), tried."""
    import errno

    ro = tmp_path / "mnt"
    ro.mkdir()
    real_mkdir = os.mkdir

    def mkdir(path, *args, **kw):
        if str(path).startswith(str(ro)):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_mkdir(path, *args, **kw)

    monkeypatch.setattr(outdir.os, "mkdir", mkdir)
    with pytest.raises(OutputDirError) as info:
        check_output_dir(ro / "run")
    assert str(info.value) == (
        f"--out: must be in a directory this process can write to, got {ro / 'run'} "
        f"(cannot create a directory in {ro}: Read-only file system)"
    )


def test_a_dead_writers_leftover_is_removed_by_the_next_run_and_a_live_ones_kept(tmp_path):
    import subprocess
    import sys

    from rehab_ilc.io.outdir import atomic_output_dir

    out = tmp_path / "run"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    gone = tmp_path / f".run.tmp-{int(dead.stdout)}-abcd"
    alive = tmp_path / f".run.tmp-{os.getpid()}-beef"
    for d in (gone, alive):
        d.mkdir()
        (d / "results.nc").write_bytes(b"partial")
    with atomic_output_dir(out) as tmp:
        (tmp / "summary.json").write_text("{}")
    assert not gone.exists() and alive.is_dir() and (out / "summary.json").is_file()
