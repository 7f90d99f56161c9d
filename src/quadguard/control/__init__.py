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
    "variants_of",
]

#: the composite-barrier variants' names, in the order of ``CompositeBarrier.variants()``
VARIANTS = tuple(CompositeBarrier.variants())


def variants_of(name: str) -> tuple[str, ...]:
    """The variant names of the controller called ``name`` on the command line."""
    cls = CONTROLLERS[name]
    return tuple(cls.variants()) if hasattr(cls, "variants") else ("default",)


def make_controller(name: str, variant: str = "default", observer_bandwidth: float | None = None):
    """A controller by its CLI name (``composite_barrier`` with a variant, or a baseline);
    ``observer_bandwidth`` (rad/s) replaces the attacker observer's (composite_barrier
    variants that use the observer, and cbf_qp)."""
    import dataclasses
    import math

    from quadguard.control.observer import AttackerObserver
    from quadguard.errors import QuadguardError

    if name not in CONTROLLERS:
        raise QuadguardError(
            f"unknown controller '{name}'; choose one of: {', '.join(CONTROLLERS)}"
        )
    if observer_bandwidth is not None and not (math.isfinite(observer_bandwidth) and observer_bandwidth > 0):
        raise QuadguardError(f"--observer-bandwidth must be a positive number of rad/s; got {observer_bandwidth}")
    if name == "composite_barrier":
        if variant not in VARIANTS:
            raise QuadguardError(f"unknown variant '{variant}'; choose one of: {', '.join(VARIANTS)}")
        variants = CompositeBarrier.variants()
        ctrl = variants[variant]
        if observer_bandwidth is None:
            return ctrl
        if ctrl.attacker_velocity != "observer":
            *others, last = (f"'{v}'" for v, c in variants.items() if c.attacker_velocity == "observer")
            raise QuadguardError(
                f"variant '{variant}' estimates the attacker velocity with the RBF network and has no observer; "
                f"--observer-bandwidth needs {', '.join(others)} or {last}"
            )
        return dataclasses.replace(ctrl, observer=AttackerObserver(bandwidth=float(observer_bandwidth), noise_budget=None))
    if variant not in variants_of(name):
        raise QuadguardError(
            f"controller '{name}' has no variant '{variant}'; choose one of: {', '.join(variants_of(name))}"
        )
    if name == "cbf_qp":
        ctrl = CBFQP.variants()[variant]
        if observer_bandwidth is None:
            return ctrl
        return dataclasses.replace(ctrl, observer_bandwidth=float(observer_bandwidth), observer_noise_budget=None)
    if observer_bandwidth is None:
        return CONTROLLERS[name]()
    raise QuadguardError(f"controller '{name}' has no attacker observer; drop --observer-bandwidth")
