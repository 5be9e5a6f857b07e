"""Output directories: complete or as they were, never a mix; refused before any work when
they cannot be used; and never a directory rehab-ilc did not write replaced, nor a link's target."""

import os
import shutil
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from rehab_ilc.io import outdir
from rehab_ilc.io.outdir import (
    MARKER,
    OutputDirError,
    atomic_file,
    atomic_output_dir,
    check_output_dir,
    has_marker,
    mark_output_dir,
    write_marker,
    write_text_atomic,
)
from rehab_ilc.testing import unprivileged


def _tree(root):
    """``{relative path: bytes}`` of every file under ``root``, rehab-ilc's marker left out."""
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file() and p.name != MARKER
    }


def _result(path, files):
    """A directory as rehab-ilc writes it: ``files`` and the marker."""
    path.mkdir(parents=True)
    write_marker(path)
    for name, text in files.items():
        (path / name).parent.mkdir(parents=True, exist_ok=True)
        (path / name).write_text(text)
    return path


def _foreign(path):
    """A directory somebody else wrote: what --overwrite must never remove."""
    path.mkdir(parents=True)
    (path / "thesis.tex").write_text("years of work")
    (path / "data").mkdir()
    (path / "data" / "raw.csv").write_text("1,2,3")
    return path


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
    assert has_marker(out)  # rehab-ilc's own, and so the only kind --overwrite will replace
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
    out = _result(tmp_path / "run", {"old.txt": "old", "figs/f.png": "png"})
    with atomic_output_dir(out, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
        assert _tree(out) == {"old.txt": b"old", "figs/f.png": b"png"}  # intact until the new one is complete
    assert _tree(out) == {"new.txt": b"new"}
    assert _siblings(out) == []


def test_a_failure_while_writing_leaves_the_old_directory_and_no_temporary(tmp_path):
    out = _result(tmp_path / "run", {"old.txt": "old"})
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


@pytest.mark.parametrize("overwrite", [False, True])
def test_overwrite_never_replaces_a_directory_rehab_ilc_did_not_write(tmp_path, overwrite):
    """As root too (the suite runs as root in CI): permissions do not decide, the marker does."""
    out = _foreign(tmp_path / "thesis")
    before = _tree(out)
    with pytest.raises(OutputDirError) as info:
        with atomic_output_dir(out, overwrite=overwrite):
            pytest.fail("a foreign directory must not be offered for writing")
    msg = str(info.value)
    assert msg.startswith("--out: ") and str(out) in msg and "\n" not in msg
    if overwrite:  # says why, and what is in it
        assert "only a directory rehab-ilc wrote" in msg and "data, thesis.tex" in msg
    assert _tree(out) == before and not (out / MARKER).exists() and _siblings(out) == []


def test_a_marker_that_is_a_link_or_not_ours_does_not_count(tmp_path):
    out = _foreign(tmp_path / "d")
    elsewhere = _result(tmp_path / "ours", {})
    (out / MARKER).symlink_to(elsewhere / MARKER)  # a link to a real marker
    assert not has_marker(out)
    (out / MARKER).unlink()
    (out / MARKER).write_text('{"written_by": "someone else"}')
    assert not has_marker(out)
    with pytest.raises(OutputDirError, match="only a directory rehab-ilc wrote"):
        check_output_dir(out, overwrite=True)


@pytest.mark.parametrize("target", ["foreign", "ours"])
@pytest.mark.parametrize("overwrite", [False, True])
def test_out_that_is_a_symlink_is_refused_and_its_target_left_alone(tmp_path, target, overwrite):
    real = _foreign(tmp_path / "disk") if target == "foreign" else _result(tmp_path / "disk", {"old.txt": "old"})
    before = _tree(real)
    link = tmp_path / "runs"
    link.symlink_to(real)
    with pytest.raises(OutputDirError) as info:
        with atomic_output_dir(link, overwrite=overwrite):
            pytest.fail("a link must not be offered for writing")
    msg = str(info.value)
    assert msg.startswith("--out: must not be a symbolic link") and str(link) in msg and str(real) in msg
    assert link.is_symlink() and os.readlink(link) == str(real) and _tree(real) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["disk", "runs"]  # no temporary anywhere
    # a dangling link is refused as well (it would be created through)
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    with pytest.raises(OutputDirError, match="must not be a symbolic link"):
        check_output_dir(dangling)
    assert not (tmp_path / "nowhere").exists()


def test_a_link_in_the_parent_path_is_followed_and_only_the_last_entry_replaced(tmp_path):
    """``runs -> /data/runs`` is an ordinary place to write: the result goes into the link's
    target directory, and --overwrite replaces the result there, never the linked directory."""
    disk = tmp_path / "disk"
    disk.mkdir()
    (disk / "notes.txt").write_text("keep")
    link = tmp_path / "runs"
    link.symlink_to(disk)
    with atomic_output_dir(link / "paper") as tmp:
        (tmp / "a.txt").write_text("1")
    assert _tree(disk / "paper") == {"a.txt": b"1"}
    with atomic_output_dir(link / "paper", overwrite=True) as tmp:
        (tmp / "b.txt").write_text("2")
    assert _tree(disk) == {"notes.txt": b"keep", "paper/b.txt": b"2"} and link.is_symlink()
    # nested: a link inside the linked directory, to a foreign one, as the last component
    _foreign(tmp_path / "other")
    (disk / "inner").symlink_to(tmp_path / "other")
    with pytest.raises(OutputDirError, match="must not be a symbolic link"):
        check_output_dir(link / "inner", overwrite=True)
    # and `..` through a link: the foreign parent of the link's target is not ours either
    with pytest.raises(OutputDirError):
        check_output_dir(link / "inner" / ".." / "notes.txt", overwrite=True)
    assert _tree(tmp_path / "other") == {"thesis.tex": b"years of work", "data/raw.csv": b"1,2,3"}


@pytest.fixture
def shared_dir():
    """A world-writable sticky directory like /tmp, inside a temporary directory of this test's
    own, where an unprivileged user can put a link while root writes a result."""
    why = unprivileged.reason_unavailable()
    if why:
        pytest.skip(why)
    base = tempfile.mkdtemp(prefix="rehab_ilc-shared-")
    os.chmod(base, 0o755)
    shared = os.path.join(base, "tmp")
    os.mkdir(shared)
    os.chmod(shared, 0o1777)
    yield base, shared
    shutil.rmtree(base, ignore_errors=True)


def _as_nobody(code: str) -> None:
    unprivileged.run_as_nobody(code)


@pytest.mark.parametrize("exchange", [True, False], ids=["exchange", "rename-aside"])
def test_a_link_swapped_in_while_a_result_is_written_is_never_followed(shared_dir, monkeypatch, exchange):
    """The attack of a local user: between root's check and root's rename, the result directory
    in a shared place is replaced by a link to a directory of root's. Nothing of it is removed."""
    if not exchange:
        monkeypatch.setattr(outdir, "_exchange", lambda a, b: False)
    base, shared = shared_dir
    precious = _foreign(Path(base) / "etc")  # root's, outside the shared directory
    before = _tree(precious)
    out = Path(shared) / "run"
    _as_nobody(  # the attacker's own result directory, marked as rehab-ilc's
        f"import os; os.mkdir({str(out)!r}); open(os.path.join({str(out)!r}, {MARKER!r}), 'w')"
        f'.write(\'{{"written_by": "rehab_ilc"}}\')'
    )
    with pytest.raises(OutputDirError, match="was replaced by another while this ran") as info:
        with atomic_output_dir(out, overwrite=True) as tmp:
            (tmp / "new.txt").write_text("new")
            _as_nobody(f"import os, shutil; shutil.rmtree({str(out)!r}); os.symlink({str(precious)!r}, {str(out)!r})")
    assert _tree(precious) == before and has_marker(precious) is False
    assert out.is_symlink() and os.readlink(out) == str(precious)
    kept = [p for p in out.parent.iterdir() if p.name.startswith(".run.tmp-")]
    assert len(kept) == 1 and str(kept[0]) in str(info.value) and _tree(kept[0]) == {"new.txt": b"new"}


def test_a_foreign_directory_swapped_in_while_a_result_is_written_is_kept(tmp_path):
    out = _result(tmp_path / "run", {"old.txt": "old"})
    with pytest.raises(OutputDirError, match="was replaced by another while this ran"):
        with atomic_output_dir(out, overwrite=True) as tmp:
            (tmp / "new.txt").write_text("new")
            shutil.rmtree(out)
            _foreign(out)
    assert _tree(out) == {"thesis.tex": b"years of work", "data/raw.csv": b"1,2,3"}


def test_the_home_directory_and_one_in_it_that_is_not_ours_are_never_emptied(tmp_path, monkeypatch):
    home = tmp_path / "home"
    docs = _foreign(home / "Documents")
    monkeypatch.setenv("HOME", str(home))
    (home / "x").write_text("x")
    for out in (home, docs, "~/Documents"):
        with pytest.raises(OutputDirError):
            check_output_dir(os.path.expanduser(str(out)), overwrite=True)
    write_marker(home)  # a marker does not make the home directory a result
    with pytest.raises(OutputDirError, match="must not be the current, home or root"):
        check_output_dir(home, overwrite=True)
    with pytest.raises(OutputDirError):
        check_output_dir("/", overwrite=True)
    assert _tree(docs) == {"thesis.tex": b"years of work", "data/raw.csv": b"1,2,3"}


def test_a_directory_filled_in_place_is_marked(tmp_path):
    out = tmp_path / "study"
    mark_output_dir(out, "study")
    assert has_marker(out) and '"what": "study"' in (out / MARKER).read_text()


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


def _read_only_mount(root, monkeypatch):
    """``root``, made, where creating anything inside answers as a read-only mount does."""
    import errno

    root.mkdir()
    real_mkdir = os.mkdir

    def mkdir(path, *args, **kw):
        if str(path).startswith(str(root) + os.sep):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_mkdir(path, *args, **kw)

    monkeypatch.setattr(outdir.os, "mkdir", mkdir)
    return root


def test_a_read_only_file_system_is_refused(tmp_path, monkeypatch):
    """As a read-only mount answers (permissions do not tell: root may pass them), tried."""
    ro = _read_only_mount(tmp_path / "mnt", monkeypatch)
    with pytest.raises(OutputDirError) as info:
        check_output_dir(ro / "run")
    assert str(info.value) == (
        f"--out: must be in a directory this process can write to, got {ro / 'run'} "
        f"(cannot create a directory in {ro}: Read-only file system)"
    )


def test_a_dead_writers_leftover_is_removed_by_the_next_run_and_a_live_ones_kept(tmp_path):

    from rehab_ilc.io.outdir import atomic_output_dir

    out = tmp_path / "run"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    gone = tmp_path / f".run.tmp-{int(dead.stdout)}-abcd"
    alive = tmp_path / f".run.tmp-{os.getpid()}-beef"
    for d in (gone, alive):
        _result(d, {"results.nc": "partial"})
    # named like a leftover, but not ours: never removed
    stranger = _foreign(tmp_path / f".run.tmp-{int(dead.stdout)}-cafe")
    with atomic_output_dir(out) as tmp:
        (tmp / "summary.json").write_text("{}")
    assert not gone.exists() and alive.is_dir() and (out / "summary.json").is_file()
    assert _tree(stranger) == {"thesis.tex": b"years of work", "data/raw.csv": b"1,2,3"}


def test_a_marked_directory_with_nothing_else_is_an_empty_result(tmp_path):
    """A command killed right after it made and marked its --out: the next run uses it."""
    out = tmp_path / "run"
    mark_output_dir(out, "recording")
    assert check_output_dir(out, can_overwrite=False) == out
    with atomic_output_dir(out) as tmp:
        (tmp / "x.txt").write_text("x")
    assert _tree(out) == {"x.txt": b"x"} and has_marker(out) and _siblings(out) == []


def _observe_durability(monkeypatch):
    """Record, in order, what ``os.fsync`` was called on (the path behind each descriptor) and
    each rename that publishes a result: observed, not assumed."""
    seen: list[tuple[str, str]] = []
    real_fsync, real_rename, real_replace, real_exchange = os.fsync, os.rename, os.replace, outdir._exchange

    def fsync(fd):
        seen.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def rename(a, b, *args, **kw):
        seen.append(("rename", str(b)))
        return real_rename(a, b, *args, **kw)

    def replace(a, b, *args, **kw):
        seen.append(("rename", str(b)))
        return real_replace(a, b, *args, **kw)

    def exchange(a, b):
        seen.append(("rename", str(b)))
        return real_exchange(a, b)

    monkeypatch.setattr(outdir.os, "fsync", fsync)
    monkeypatch.setattr(outdir.os, "rename", rename)
    monkeypatch.setattr(outdir.os, "replace", replace)
    monkeypatch.setattr(outdir, "_exchange", exchange)
    return seen


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc to name a descriptor's file")
@pytest.mark.parametrize("overwrite", [False, True])
def test_every_file_and_directory_is_fsynced_before_the_rename_and_the_parent_after(tmp_path, monkeypatch, overwrite):
    out = _result(tmp_path / "run", {"old.txt": "old"}) if overwrite else tmp_path / "run"
    seen = _observe_durability(monkeypatch)
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        (tmp / "summary.json").write_text("{}")
        (tmp / "trials").mkdir()
        (tmp / "trials" / "1.nc").write_bytes(b"nc")
        names = [tmp / MARKER, tmp / "summary.json", tmp / "trials" / "1.nc", tmp / "trials", tmp]
    first_rename = next(i for i, (what, _) in enumerate(seen) if what == "rename")
    synced_before = {p for what, p in seen[:first_rename] if what == "fsync"}
    assert {str(p) for p in names} <= synced_before, synced_before
    last_rename = max(i for i, (what, _) in enumerate(seen) if what == "rename")
    assert ("fsync", str(tmp_path)) in seen[last_rename + 1 :]  # the rename itself made durable


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc to name a descriptor's file")
def test_a_file_is_fsynced_before_it_replaces_the_old_one_and_its_directory_after(tmp_path, monkeypatch):
    path = tmp_path / "summary.json"
    seen = _observe_durability(monkeypatch)
    write_text_atomic(path, "new")
    (i,) = [i for i, (what, _) in enumerate(seen) if what == "rename"]
    assert [w for w, p in seen[:i] if w == "fsync" and p.startswith(str(tmp_path / ".summary.json.tmp-"))]
    assert ("fsync", str(tmp_path)) in seen[i + 1 :]


@pytest.mark.parametrize(("n", "tail"), [(5, ""), (6, " and 1 more"), (8, " and 3 more")])
def test_a_refusal_lists_five_entries_and_counts_the_rest(tmp_path, n, tail):
    out = tmp_path / "d"
    out.mkdir()
    names = [f"f{i}" for i in range(n)]
    for name in names:
        (out / name).write_text("x")
    with pytest.raises(OutputDirError) as info:
        check_output_dir(out, overwrite=True)
    assert f"which holds {', '.join(names[:5])}{tail}; give a new directory" in str(info.value)


def test_a_directory_that_cannot_be_listed_is_named_so(tmp_path, monkeypatch):
    out = _foreign(tmp_path / "d")

    def listdir(path):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(outdir.os, "listdir", listdir)
    with pytest.raises(OutputDirError, match=r"which holds \(cannot be listed\)"):
        check_output_dir(out, overwrite=True)


def test_a_result_of_ours_is_refused_without_overwrite(tmp_path):
    out = _result(tmp_path / "run", {"old.txt": "old"})
    with pytest.raises(OutputDirError, match="pass --overwrite to replace it whole"):
        check_output_dir(out)
    assert _tree(out) == {"old.txt": b"old"}


def test_a_result_of_ours_written_meanwhile_is_not_replaced_without_overwrite(tmp_path):
    """Another run filled OUT while this one wrote: without --overwrite it is kept, marker or not."""
    out = tmp_path / "run"
    with pytest.raises(OutputDirError, match="filled while this ran"):
        with atomic_output_dir(out) as tmp:
            (tmp / "mine.txt").write_text("mine")
            _result(out, {"theirs.txt": "theirs"})
    assert _tree(out) == {"theirs.txt": b"theirs"}


def test_the_working_directory_reached_through_a_linked_parent_is_never_replaced(tmp_path, monkeypatch):
    project = _result(tmp_path / "real" / "project", {"code.py": "precious"})
    (project / "src").mkdir()
    monkeypatch.chdir(project / "src")
    (tmp_path / "alias").symlink_to(tmp_path / "real")
    with pytest.raises(OutputDirError, match="must not be the current, home or root directory or one holding"):
        check_output_dir(tmp_path / "alias" / "project", overwrite=True)
    assert (project / "code.py").read_text() == "precious"


def test_an_existing_directory_on_a_read_only_file_system_is_refused(tmp_path, monkeypatch):
    out = _read_only_mount(tmp_path / "mnt", monkeypatch)
    with pytest.raises(OutputDirError, match=f"cannot create a directory in {out}: Read-only file system"):
        check_output_dir(out)


def test_marking_makes_missing_parents_and_the_marker_is_on_disk(tmp_path, monkeypatch):
    sizes = {}
    real_fsync = os.fsync

    def fsync(fd):
        sizes[os.readlink(f"/proc/self/fd/{fd}")] = os.fstat(fd).st_size
        return real_fsync(fd)

    monkeypatch.setattr(outdir.os, "fsync", fsync)
    out = tmp_path / "a" / "b" / "recording"
    mark_output_dir(out, "recording")
    assert has_marker(out)
    # fsynced with its whole content written (flushed first), not an empty file
    assert sizes[str(out / MARKER)] == (out / MARKER).stat().st_size > 0


def test_fsyncing_a_tree_leaves_no_descriptor_open(tmp_path):
    for i in range(50):
        (tmp_path / f"f{i}").write_text("x")
    before = len(os.listdir("/proc/self/fd"))
    outdir.fsync_tree(tmp_path)
    assert len(os.listdir("/proc/self/fd")) == before


def test_a_file_that_cannot_be_made_durable_is_never_published(tmp_path, monkeypatch):
    import errno

    real_fsync = os.fsync

    def fsync(fd):
        if not os.path.isdir(os.readlink(f"/proc/self/fd/{fd}")):
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        return real_fsync(fd)

    out = tmp_path / "run"
    with pytest.raises(OSError, match="Input/output error"):
        with atomic_output_dir(out) as tmp:
            monkeypatch.setattr(outdir.os, "fsync", fsync)
            (tmp / "results.nc").write_text("data")
    assert not out.exists() and _siblings(out) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="renameat2 is Linux's")
def test_exchange_swaps_two_directories_in_one_step_on_linux(tmp_path):
    a, b = _result(tmp_path / "a", {"x": "a"}), _result(tmp_path / "b", {"x": "b"})
    assert outdir._exchange(a, b) is True
    assert (a / "x").read_text() == "b" and (b / "x").read_text() == "a"
    with pytest.raises(FileNotFoundError):  # an error other than "cannot swap here" is raised, not hidden
        outdir._exchange(a, tmp_path / "missing")


def test_the_swap_is_made_durable_before_the_old_result_is_removed(tmp_path, monkeypatch):
    out = _result(tmp_path / "run", {"old.txt": "old"})
    seen = _observe_durability(monkeypatch)
    real_rmtree = shutil.rmtree

    def rmtree(path, *args, **kw):
        seen.append(("rmtree", str(path)))
        return real_rmtree(path, *args, **kw)

    monkeypatch.setattr(outdir.shutil, "rmtree", rmtree)
    with atomic_output_dir(out, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
    swap = max(i for i, (what, _) in enumerate(seen) if what == "rename")
    removal = next(i for i, (what, _) in enumerate(seen) if what == "rmtree")
    assert ("fsync", str(tmp_path)) in seen[swap:removal]


def test_a_result_of_ours_is_refused_for_a_command_without_overwrite(tmp_path):
    out = _result(tmp_path / "rec", {"cycles.bin": "x"})
    with pytest.raises(OutputDirError, match="must be a new or empty directory, got"):
        check_output_dir(out, overwrite=True, can_overwrite=False)


@pytest.mark.parametrize("exchange", [True, False], ids=["exchange", "rename-aside"])
def test_a_directory_replaced_in_the_instant_of_the_swap_is_put_back(tmp_path, monkeypatch, exchange):
    """The narrowest window: OUT is checked, then replaced by a foreign directory just before the
    swap. What was swapped out is checked again, put back where it was, and left whole."""
    out = _result(tmp_path / "run", {"old.txt": "old"})
    aside = tmp_path / "aside"
    first: list[int] = []

    def intrude():
        first.append(1)
        os.rename(out, aside)
        _foreign(out)

    if exchange:
        real_exchange = outdir._exchange

        def late_exchange(a, b):
            if not first:
                intrude()
            return real_exchange(a, b)

        monkeypatch.setattr(outdir, "_exchange", late_exchange)
    else:
        monkeypatch.setattr(outdir, "_exchange", lambda a, b: False)
        real_rename = os.rename

        def late_rename(a, b, *args, **kw):
            if Path(a) == out and not first:
                intrude()
            return real_rename(a, b, *args, **kw)

        monkeypatch.setattr(outdir.os, "rename", late_rename)
    with pytest.raises(OutputDirError, match="was replaced by another while this ran"):
        with atomic_output_dir(out, overwrite=True) as tmp:
            (tmp / "new.txt").write_text("new")
    assert _tree(out) == {"thesis.tex": b"years of work", "data/raw.csv": b"1,2,3"} and not has_marker(out)
    kept = [p for p in tmp_path.iterdir() if p.name.startswith(".run.tmp-")]
    assert len(kept) == 1 and _tree(kept[0]) == {"new.txt": b"new"}


def _unremovable(monkeypatch, name):
    """Make every file called ``name`` impossible to remove (a file busy on a network file
    system, a permission an administrator set): removing an old result or a leftover fails."""
    import errno

    real_unlink = os.unlink

    def unlink(path, *args, **kw):
        if os.path.basename(path) == name:
            raise OSError(errno.EBUSY, os.strerror(errno.EBUSY), str(path))
        return real_unlink(path, *args, **kw)

    monkeypatch.setattr(os, "unlink", unlink)


def test_an_old_result_that_cannot_be_removed_does_not_fail_the_new_one(tmp_path, monkeypatch):
    out = _result(tmp_path / "run", {"busy.nc": "old"})
    _unremovable(monkeypatch, "busy.nc")
    with atomic_output_dir(out, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert _tree(out) == {"new.txt": b"new"}  # published; what could not be removed stays hidden beside it


def test_a_leftover_that_cannot_be_removed_does_not_stop_the_next_run(tmp_path, monkeypatch):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    _result(tmp_path / f".run.tmp-{int(dead.stdout)}-abcd", {"busy.nc": "partial"})
    _unremovable(monkeypatch, "busy.nc")
    with atomic_output_dir(tmp_path / "run") as tmp:
        (tmp / "x.txt").write_text("x")
    assert _tree(tmp_path / "run") == {"x.txt": b"x"}


def test_a_failure_while_writing_is_the_error_reported_even_if_cleaning_up_fails(tmp_path, monkeypatch):
    _unremovable(monkeypatch, "half.nc")
    with pytest.raises(RuntimeError, match="disk on fire"):
        with atomic_output_dir(tmp_path / "run") as tmp:
            (tmp / "half.nc").write_text("half")
            raise RuntimeError("disk on fire")
    assert not (tmp_path / "run").exists()


def test_a_leftover_of_another_host_is_never_removed(tmp_path):
    """On a disk shared between machines, a pid that is dead here may be writing there."""
    import json

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    theirs = _result(tmp_path / f".run.tmp-{int(dead.stdout)}-abcd", {"results.nc": "partial"})
    mark = json.loads((theirs / MARKER).read_text())
    (theirs / MARKER).write_text(json.dumps({**mark, "host": "another-machine"}))
    with atomic_output_dir(tmp_path / "run") as tmp:
        (tmp / "x.txt").write_text("x")
    assert _tree(theirs) == {"results.nc": b"partial"}
