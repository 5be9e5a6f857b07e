"""What the self-contained HTML reports share: the Jinja2 templates' environment, one
stylesheet and the macros for tables and figures, and figures drawn without pyplot and inlined
as PNG.

The study and tuning report (:mod:`rehab_ilc.studies.report`) and the patient's progress report
(:mod:`rehab_ilc.therapy.report`) compute their numbers and hand them to a template shipped
with their package (``templates/*.html.j2``). Each of those extends ``report.html.j2`` of this
package, which inlines ``report.css``, and imports its macros from ``macros.html.j2``. A page
opens offline: its style is inline, its figures are ``<img>`` tags whose data is the PNG
itself, and it has no script. Every value a template shows is HTML-escaped unless it is
:class:`markupsafe.Markup` (the figures' ``<img>`` tags, made here).
"""

from __future__ import annotations

import base64
import functools
import io
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import jinja2
    from markupsafe import Markup
    from matplotlib.figure import Figure

__all__ = ["Cell", "agg_figure", "figure_img", "render"]


@dataclass(frozen=True)
class Cell:
    """A table cell whose ``<td>`` has a CSS class: ``num`` right-aligns a number; the
    progress report's ``warm`` and ``cold`` colour how a block started."""

    text: str
    cls: str = "num"

    def __str__(self) -> str:
        return self.text


def agg_figure(figsize: tuple[float, float], dpi: float, **kw: Any) -> Figure:
    """A matplotlib Figure on the Agg canvas (no pyplot: no global state, nothing needs a screen).

    Parameters
    ----------
    figsize : tuple of float
        ``(width, height)`` of the figure in inches.
    dpi : float
        The figure's resolution (dots per inch).
    **kw : Any
        Further keyword arguments of :class:`matplotlib.figure.Figure`.

    Returns
    -------
    matplotlib.figure.Figure
        The figure, attached to a ``FigureCanvasAgg``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi, **kw)
    FigureCanvasAgg(fig)
    return fig


def figure_img(fig: Figure, alt: str, dpi: float) -> Markup:
    """``fig`` as an inline PNG ``<img>``, ready for a template; the figure is cleared (its
    memory freed) afterwards.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure to inline (on a canvas, as :func:`agg_figure` makes it).
    alt : str
        The image's ``alt`` text (escaped).
    dpi : float
        The PNG's resolution (dots per inch).

    Returns
    -------
    markupsafe.Markup
        ``<img src="data:image/png;base64,...">`` with the PNG as its data, not escaped again by a
        template.
    """
    from markupsafe import Markup

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi)
    finally:
        fig.clear()
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return Markup('<img src="data:image/png;base64,{}" alt="{}">').format(data, alt)


@functools.cache
def _environment(package: str) -> jinja2.Environment:
    import jinja2

    env = jinja2.Environment(
        loader=jinja2.ChoiceLoader(
            [jinja2.PackageLoader(package, "templates"), jinja2.PackageLoader("rehab_ilc.io", "templates")]
        ),
        autoescape=True,
        undefined=jinja2.StrictUndefined,  # a name the report module forgot fails, not renders empty
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.tests["cell"] = lambda v: isinstance(v, Cell)
    return env


def render(package: str, template: str, **context: Any) -> str:
    """The page ``template`` (of ``package``'s ``templates`` folder) rendered with ``context``.

    Parameters
    ----------
    package : str
        The package whose ``templates`` folder holds the page, e.g. ``"rehab_ilc.therapy"``;
        the shared ``report.html.j2``, ``macros.html.j2`` and ``report.css`` are found beside.
    template : str
        The template's file name.
    **context
        The values the template shows.

    Returns
    -------
    str
        The HTML document, ending in a newline.
    """
    text = _environment(package).get_template(template).render(**context)
    return text if text.endswith("\n") else text + "\n"
