"""Typed errors of the plant. Each subclasses a builtin so callers can catch either."""


class CaseError(ValueError):
    """A case file or dictionary is malformed; the message names the first bad field."""


class UnknownNameError(KeyError):
    """A bus, line, generator, case or experiment name does not exist; the message lists the known ones."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable
        return str(self.args[0]) if self.args else ""


class PowerFlowError(RuntimeError):
    """The Newton-Raphson power flow did not converge; the message gives the iteration count and mismatch."""


class SingularNetworkError(RuntimeError):
    """A network matrix (Y-bus, its Kron reduction, the stator-network system) is singular."""


class ActionError(ValueError):
    """An action has the wrong shape, a NaN or an infinite entry."""


class SimulationError(RuntimeError):
    """The integration produced non-finite states or the step is too large for the fastest mode."""
