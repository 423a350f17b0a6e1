"""The adapter interface of the closed loop (``Adapter``) and the built-in controls' adapter
(``BuiltinAdapter``); ``trainers.controller_factory`` documents both and re-exports them."""
from __future__ import annotations

import math

import numpy as np

from .controller_settings import ControllerError

__all__ = ["Adapter", "BuiltinAdapter"]


class Adapter:
    """Common interface (``trainers.controller_factory``).

    Attributes
    ----------
    kind : str
    generators : list of str
        Controlled generators (empty for built-in controls).
    n_models : int
        Bank size (0 for built-in controls).
    learn_info : dict
        After :meth:`act`: ``weights`` (B, n) or None, ``loss`` E(k) (B,) or None,
        ``innovations`` (B, n, ny) or None, ``grad_norm`` (float, NaN when no update),
        ``skipped`` (total), ``skipped_nonfinite``, ``skipped_limit``, ``updates``; MPC adapters
        also ``qp_fallbacks`` (samples whose bounded MPC solve took the safe fallback of
        ``torchmpc.mpc`` at its iteration cap, counted per controlled generator).
    """

    kind = ""
    generators: list = []
    n_models = 0

    def act(self, obs: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def checkpoint(self) -> dict:
        return {}

    def restore(self, state: dict) -> None:
        pass

    @property
    def learn_info(self) -> dict:
        return self._info


class BuiltinAdapter(Adapter):
    """``pi`` / ``avr-pss``: the plant's own controls run; the action is empty."""

    def __init__(self, kind: str, env):
        if env.action_shape[0] != 0:
            raise ControllerError(f"controller {kind!r} uses the built-in controls, but the env has external "
                                  f"generators {list(env.action_names)}; build the env with external=[]")
        self.kind = kind
        self.generators = []
        self._action = np.zeros(0)
        self._info = {"weights": None, "loss": None, "innovations": None, "grad_norm": math.nan,
                      "skipped": 0, "skipped_nonfinite": 0, "skipped_limit": 0, "updates": 0}

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self._action
