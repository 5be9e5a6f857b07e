"""The configuration reference page is generated from the models, lists every key, and is
what the generator makes of the models on disk (so it cannot drift)."""

import re
from pathlib import Path

from rehab_ilc.io import config_reference as ref

PAGE = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


def test_every_key_has_a_meaning_and_nothing_else_does():
    keys = ref.keys()
    assert len(keys) > 100
    assert sorted(k for k in keys if k not in ref.DESCRIPTIONS) == []
    assert sorted(k for k in ref.DESCRIPTIONS if k not in keys) == []


def test_the_page_lists_every_key_once_under_its_section():
    text = PAGE.read_text(encoding="utf-8")
    listed, section = [], None
    for line in text.splitlines():
        m = re.match(r"## `\[([\w.]+)\]`", line)
        if m:
            section = m.group(1)
        m = re.match(r"\| `(\w+)` \|", line)
        if m and section:
            listed.append(f"{section}.{m.group(1)}")
    assert listed == ref.keys()


def test_the_page_is_what_the_generator_makes():
    assert PAGE.read_text(encoding="utf-8") == ref.reference_markdown(), (
        "docs/configuration.md is stale: python -m rehab_ilc.io.config_reference docs/configuration.md"
    )


def test_the_reference_shows_ranges_and_defaults_from_the_models():
    text = ref.reference_markdown()
    assert "| `dt` | float | > 0 | 0.0001 |" in text
    assert "| `substeps` | integer | >= 1, <= 1000 | 1 |" in text
    assert "`pd`, `pid`, `pid_ilc`, `ailc`, `combined`, `d_ilc`" in text
