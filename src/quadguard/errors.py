"""Errors quadguard raises for bad input. The CLI prints their message on one line
and exits with code 2; none of them is a bug."""


class QuadguardError(Exception):
    """Base class of user-facing errors: the message says what is wrong and how to fix it."""


class ScenarioError(QuadguardError, ValueError):
    """A scenario (built-in name, file or object) is malformed or out of range."""


class InfeasibleScenarioError(ScenarioError):
    """The scenario violates a constraint (or the barrier's domain) at t = 0."""
