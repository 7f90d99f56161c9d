"""Position controllers. Each feeds the shared thrust/attitude extraction and
attitude loop of :mod:`quadguard.control.attitude`.

``CONTROLLERS`` maps the command-line name of each controller to its class.
"""

from quadguard.control.base import AbstractController, ControlOutput
from quadguard.control.cbf_qp import CBFQP, CBFQPState
from quadguard.control.composite_barrier import CompositeBarrier, CompositeBarrierState
from quadguard.control.potential_field import PotentialField, PotentialFieldState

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
    "VARIANTS",
    "make_controller",
]

#: the composite-barrier variants' names, in the order of ``CompositeBarrier.variants()``
VARIANTS = tuple(CompositeBarrier.variants())


def make_controller(name: str, variant: str = "default"):
    """A controller by its CLI name (``composite_barrier`` with a variant, or a baseline)."""
    from quadguard.errors import QuadguardError

    if name not in CONTROLLERS:
        raise QuadguardError(
            f"unknown controller '{name}'; choose one of: {', '.join(CONTROLLERS)}"
        )
    if name == "composite_barrier":
        if variant not in VARIANTS:
            raise QuadguardError(f"unknown variant '{variant}'; choose one of: {', '.join(VARIANTS)}")
        return CompositeBarrier.variants()[variant]
    return CONTROLLERS[name]()
