"""Typed errors of the controller library. Each subclasses a builtin so callers can catch either."""


class ShapeError(ValueError):
    """A tensor or matrix has the wrong shape; the message gives the expected and the received shape."""


class NonFiniteError(ValueError):
    """An input (measurement, reference, weight) contains NaN or infinity."""


class ModelBankError(ValueError):
    """A bank model is invalid: unstable or ill-conditioned after discretisation, or inconsistent sizes."""


class SingularProblemError(RuntimeError):
    """The MPC Hessian is singular or not positive definite (for example zero move weights)."""


class UnknownOptionError(ValueError):
    """An option name (gradient path, activation, weighting kind) is not one of the documented choices."""
