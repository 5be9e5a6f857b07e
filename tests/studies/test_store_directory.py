"""A study's or a tuning's --out: claimed whole, marked as rehab-ilc's, never through a link."""

import pytest

from rehab_ilc.io.outdir import MARKER, has_marker
from rehab_ilc.studies.spec import StudyError
from rehab_ilc.studies.store import claim_directory

RESOLVED = {"base": {"simulation": {"iterations": 2}}, "population": {"size": 4}}


def test_a_new_directory_is_claimed_and_marked(tmp_path):
    out = tmp_path / "study"
    claim_directory(out, "study.toml", RESOLVED, "study")
    assert has_marker(out) and sorted(p.name for p in out.iterdir()) == [MARKER, "study.toml"]
    claim_directory(out, "study.toml", RESOLVED, "study")  # the same study: reopened


def test_a_directory_killed_right_after_its_marker_is_claimed_again(tmp_path):
    out = tmp_path / "study"
    claim_directory(out, "study.toml", RESOLVED, "study")
    (out / "study.toml").unlink()  # as if killed between the marker and study.toml
    claim_directory(out, "study.toml", RESOLVED, "study")
    assert (out / "study.toml").is_file()


def test_a_link_is_refused_and_its_target_left_alone(tmp_path):
    target = tmp_path / "disk"
    target.mkdir()
    link = tmp_path / "runs"
    link.symlink_to(target)
    with pytest.raises(StudyError, match="--out: must not be a symbolic link"):
        claim_directory(link, "study.toml", RESOLVED, "study")
    assert list(target.iterdir()) == []


def test_a_foreign_directory_is_refused(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep")
    with pytest.raises(StudyError, match="is not empty and holds no study.toml"):
        claim_directory(out, "study.toml", RESOLVED, "study")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
