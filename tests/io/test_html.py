"""The reports' shared templates: one stylesheet, escaping by default, cells and figures from
the macros, and a template that names a value its report module did not give fails."""

import base64
import re
from importlib import resources
from pathlib import Path

import jinja2
import pytest

import rehab_ilc
from rehab_ilc.io.html import Cell, agg_figure, figure_img, render

STYLESHEET = (resources.files("rehab_ilc.io") / "templates" / "report.css").read_text(encoding="utf-8")
REPORTS = ("rehab_ilc/therapy/report.py", "rehab_ilc/studies/report.py")


def _study_page(**view):
    """The study page with ``view`` as its sections' values."""
    s = {
        "describe": [["preset", "robust"]],
        "study_toml": None,
        "what": "RMS position error (deg)",
        "status": {"rows": [["members", Cell("3")]], "pending": 0, "members": 3},
        "convergence": None,
        "failures": {"figure": "", "head": ["grid point"], "rows": [], "reasons": []},
        "sensitivity": None,
        "chunks": [],
    }
    s.update(view)
    return render("rehab_ilc.studies", "study.html.j2", title="T", directory="d", s=s)


def test_every_text_is_escaped_and_a_figure_is_inlined_as_png():
    fig = agg_figure((2, 1), 50)
    fig.add_subplot().plot([0, 1])
    img = figure_img(fig, 'a "quoted" <alt>', 50)
    text = _study_page(
        describe=[["<script>alert(1)</script>", "x & y"]],
        study_toml="[set]\nname = '</pre><script>'",
        failures={"figure": img, "head": ["<b>"], "rows": [], "reasons": []},
    )
    assert "<script" not in text and "&lt;script&gt;alert(1)&lt;/script&gt;" in text and "x &amp; y" in text
    assert "&lt;/pre&gt;&lt;script&gt;" in text and "<th>&lt;b&gt;</th>" in text
    data = re.search(r'<img src="data:image/png;base64,([A-Za-z0-9+/=]+)" alt="([^"]*)">', text)
    assert base64.b64decode(data.group(1))[:8] == b"\x89PNG\r\n\x1a\n"
    assert data.group(2) == "a &#34;quoted&#34; &lt;alt&gt;"


def test_a_cell_carries_its_class_and_numeric_columns_are_right_aligned():
    text = render(
        "rehab_ilc.therapy",
        "progress.html.j2",
        title="T",
        facts=[["Patient ID", "P1"], ["how", Cell("warm", "warm")], ["n", Cell("7")]],
        simulated=None,
        notes=[],
        sessions=[],
    )
    assert "<td>Patient ID</td><td>P1</td>" in text
    assert '<td class="warm">warm</td>' in text and '<td class="num">7</td>' in text
    assert "No sessions are recorded for this patient yet." in text


def test_a_value_the_report_module_did_not_give_fails_rather_than_renders_empty():
    with pytest.raises(jinja2.UndefinedError, match="sensitivity"):
        render(
            "rehab_ilc.studies",
            "study.html.j2",
            title="T",
            directory="d",
            s={
                "describe": [],
                "study_toml": None,
                "what": "",
                "status": {"rows": [], "pending": 0, "members": 0},
                "convergence": None,
                "failures": {"figure": "", "head": [], "rows": [], "reasons": []},
            },
        )


def test_both_reports_inline_the_one_stylesheet():
    pages = [
        _study_page(),
        render("rehab_ilc.therapy", "progress.html.j2", title="T", facts=[], simulated=None, notes=[], sessions=[]),
    ]
    for text in pages:
        assert text.startswith("<!DOCTYPE html>") and text.endswith("</html>\n")
        (style,) = re.findall(r"<style>\n(.*?)</style>", text, flags=re.S)
        assert style.strip() == STYLESHEET.strip()
    assert [len(re.findall(r"<style", t)) for t in pages] == [1, 1]


@pytest.mark.parametrize("module", REPORTS)
def test_the_report_modules_compute_values_and_leave_markup_and_style_to_the_templates(module):
    source = (Path(rehab_ilc.__file__).parent.parent / module).read_text(encoding="utf-8")
    tags = re.findall(
        r"</?(?:html|head|body|style|table|thead|tbody|tr|td|th|h[1-6]|p|ul|li|details|summary|span|div|pre)\b", source
    )
    assert not tags
    assert not re.search(r"\{\s*[a-z-]+\s*:[^}]*;", source)  # no CSS rule
