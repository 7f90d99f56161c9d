"""Publication figures: the house style (:mod:`.style`) and the figures of one run
(:mod:`.figures`, Figs 4-10 of the paper); comparison overlays take several runs."""

from quadguard.plots import figures, style  # noqa: F401
from quadguard.plots.figures import *  # noqa: F403
from quadguard.plots.style import *  # noqa: F403

__all__ = sorted(set(figures.__all__) | set(style.__all__))
