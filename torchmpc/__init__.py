"""torchmpc: adaptive multiple-model MPC (ADM-MPC) as a PyTorch library.

The controller library takes plain matrices and never imports :mod:`envs`.

Main entry points (see ``torchmpc/README.md``):

* :class:`~torchmpc.interaction.InteractionModel`, :class:`~torchmpc.bank.ModelBank`,
  :class:`~torchmpc.estimation.KalmanBank` -- models, bank, estimation (Eq. 16-28);
* :class:`~torchmpc.mpc.MultipleModelMPC` -- the weighted multiple-model MPC layer (Eq. 29-31), with
  :class:`~torchmpc.mpc.OutputConstraint` (soft bounds on predicted outputs, beyond the paper);
* :mod:`~torchmpc.weighting` -- BP weighting network (Eq. 32-33) and baselines;
* :mod:`~torchmpc.learning` -- online learning rule and gradient paths (Eq. 34-36);
* :class:`~torchmpc.controller.ADMMPC`, :class:`~torchmpc.controller.BDMMPC` -- the controllers.

Submodules are imported lazily, so ``import torchmpc`` stays cheap.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "InteractionModel": "interaction",
    "ModelBank": "bank",
    "DisturbanceModel": "bank",
    "KalmanBank": "estimation",
    "NoiseModel": "estimation",
    "MultipleModelMPC": "mpc",
    "MPCResult": "mpc",
    "OutputConstraint": "mpc",
    "BPWeightingNetwork": "weighting",
    "BayesianWeighting": "weighting",
    "FixedWeighting": "weighting",
    "SlipScheduledWeighting": "weighting",
    "weighting_features": "weighting",
    "slip_prior": "weighting",
    "prediction_loss": "learning",
    "jacobian_sign": "learning",
    "momentum_sgd": "learning",
    "GRADIENT_PATHS": "learning",
    "ADMMPC": "controller",
    "BDMMPC": "controller",
    "ControllerConfig": "controller",
    "StepResult": "controller",
}

__all__ = ["__version__"] + sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'torchmpc' has no attribute {name!r}")


def __dir__():
    return __all__
