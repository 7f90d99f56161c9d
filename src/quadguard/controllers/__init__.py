"""Position controllers. Each feeds the shared thrust/attitude extraction and
attitude loop of :mod:`quadguard.attitude`.

``CONTROLLERS`` maps the command-line name of each controller to its class.
"""

from quadguard.controllers.base import AbstractController, ControlOutput
from quadguard.controllers.composite_barrier import CompositeBarrier, CompositeBarrierState

#: command-line name -> controller class (the paper's M_1 first)
CONTROLLERS: dict[str, type[AbstractController]] = {
    "composite_barrier": CompositeBarrier,
}

__all__ = [
    "CONTROLLERS",
    "AbstractController",
    "CompositeBarrier",
    "CompositeBarrierState",
    "ControlOutput",
]
