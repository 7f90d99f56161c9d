"""Position controllers. Each feeds the shared thrust/attitude extraction and
attitude loop of :mod:`quadguard.attitude`.

``CONTROLLERS`` maps the command-line name of each controller to its class.
"""

from quadguard.controllers.base import AbstractController, ControlOutput
from quadguard.controllers.cbf_qp import CBFQP, CBFQPState
from quadguard.controllers.composite_barrier import CompositeBarrier, CompositeBarrierState
from quadguard.controllers.potential_field import PotentialField, PotentialFieldState

#: command-line name -> controller class (the paper's M_1 first)
CONTROLLERS: dict[str, type[AbstractController]] = {
    "composite_barrier": CompositeBarrier,
    "potential_field": PotentialField,  # M_2, the paper's Fig. 4 baseline
    "cbf_qp": CBFQP,  # M_3, a CBF-QP safety filter
}

__all__ = [
    "CONTROLLERS",
    "AbstractController",
    "CBFQP",
    "CBFQPState",
    "CompositeBarrier",
    "CompositeBarrierState",
    "ControlOutput",
    "PotentialField",
    "PotentialFieldState",
]
