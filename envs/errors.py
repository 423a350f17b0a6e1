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


class OutputPathError(ValueError):
    """An output path cannot be written (a file where a folder is expected or the reverse, a
    missing or unwritable parent); the message names the path and what was expected."""


def exit_code(exc: BaseException) -> int:
    """The exit code of a command that stopped on ``exc``: 2 for bad input (``ValueError`` such
    as ``CaseError`` or ``OutputPathError``, and ``LookupError`` such as ``UnknownNameError``),
    1 for a failure of the run itself (``PowerFlowError``, ``SimulationError``,
    ``SingularNetworkError``, numpy's ``LinAlgError`` and anything else)."""
    import numpy as np

    if isinstance(exc, np.linalg.LinAlgError):
        return 1
    return 2 if isinstance(exc, (ValueError, LookupError)) else 1
