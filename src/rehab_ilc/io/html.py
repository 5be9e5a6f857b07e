"""What the self-contained HTML reports share: figures drawn without pyplot and inlined as PNG.

The study and tuning report (:mod:`rehab_ilc.studies.report`) and the patient's progress report
(:mod:`rehab_ilc.therapy.report`) open offline: their figures are ``<img>`` tags whose data is
the PNG itself.
"""

from __future__ import annotations

import base64
import html
import io
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def agg_figure(figsize: tuple[float, float], dpi: float, **kw: Any) -> Figure:
    """A matplotlib Figure on the Agg canvas (no pyplot: no global state, nothing needs a screen)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi, **kw)
    FigureCanvasAgg(fig)
    return fig


def figure_img(fig: Figure, alt: str, dpi: float) -> str:
    """``fig`` as an inline PNG ``<img>`` (``alt`` escaped); the figure is cleared (its memory
    freed) afterwards."""
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi)
    finally:
        fig.clear()
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" alt="{html.escape(alt, quote=True)}">'
