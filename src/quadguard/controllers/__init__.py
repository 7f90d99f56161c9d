"""Position controllers. Each feeds the shared thrust/attitude extraction and
attitude loop of :mod:`quadguard.attitude`."""

from quadguard.controllers.base import AbstractController, ControlOutput
from quadguard.controllers.composite_barrier import CompositeBarrier, CompositeBarrierState

__all__ = ["AbstractController", "CompositeBarrier", "CompositeBarrierState", "ControlOutput"]
