"""Publication figures, by what is plotted: the house style (:mod:`.style`), one run
(:mod:`.figures`, Figs 4-10 of the paper), a comparison of controllers (:mod:`.compare`),
a sweep (:mod:`.sweep`), the animation (:mod:`.animation`) and the interactive view
(:mod:`.html`, needs plotly)."""

from quadguard.plots import figures, style  # noqa: F401
from quadguard.plots.figures import *  # noqa: F403
from quadguard.plots.style import *  # noqa: F403

__all__ = sorted(set(figures.__all__) | set(style.__all__))
