"""The documentation site builds strictly (a broken link, a missing page, a docstring the API
reference cannot read fails it), its API reference shows no raw Sphinx role, and its pages
load nothing from the network (MathJax is vendored, the fonts are the system's)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # builds the whole site: about ten seconds

ROOT = Path(__file__).resolve().parents[1]
RAW_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|data|attr|obj|exc|const):")
FETCHED = re.compile(r"<(?:script|link|img|iframe)\b[^>]*\b(?:src|href)=\"(https?:)?//[^\"]*\"")


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-5000:]
    return out


def test_the_api_reference_renders_every_role_as_a_reference_and_links_them(site):
    api = (site / "api" / "index.html").read_text()
    assert not RAW_ROLE.findall(api), RAW_ROLE.findall(api)[:10]
    # the roles became links where the reference renders their object
    assert 'href="#rehab_ilc.io.config.Config"' in api
    assert 'href="#rehab_ilc.simulation.batch.simulate_batch"' in api
    for page in site.rglob("*.html"):
        assert not RAW_ROLE.search(page.read_text()), page.relative_to(site)


def test_the_pages_load_nothing_from_the_network(site):
    fetched = {
        str(page.relative_to(site)): FETCHED.findall(text)
        for page in site.rglob("*.html")
        if FETCHED.search(text := page.read_text())
    }
    assert not fetched, fetched
    theory = (site / "theory" / "index.html").read_text()
    assert "javascripts/vendor/mathjax/tex-svg-full.js" in theory and 'class="arithmatex"' in theory


def test_the_role_converter_resolves_as_sphinx_does():
    import griffe

    spec = importlib.util.spec_from_file_location("sphinx_roles", ROOT / "docs" / "sphinx_roles.py")
    roles = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(roles)
    pkg = griffe.load("rehab_ilc", search_paths=[str(ROOT / "src")])
    load_config = pkg["io.config.load_config"]
    text = roles.convert(
        "into a :class:`Config` (:func:`~rehab_ilc.simulation.batch.simulate_batch`, :mod:`.results`, "
        ":class:`numpy.ndarray`, :func:`nowhere`)",
        load_config,
        pkg,
    )
    assert '<autoref identifier="rehab_ilc.io.config.Config" optional><code>Config</code></autoref>' in text
    assert 'identifier="rehab_ilc.simulation.batch.simulate_batch" optional><code>simulate_batch()</code>' in text
    assert 'identifier="rehab_ilc.io.results" optional><code>results</code>' in text
    assert 'identifier="numpy.ndarray" optional' in text  # outside: a link only where one renders
    assert "<code>nowhere()</code>" in text and 'identifier="nowhere"' not in text  # unknown: code alone
    assert not RAW_ROLE.search(text)
