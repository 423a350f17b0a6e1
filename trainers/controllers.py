"""Controller adapters: one interface for every controller kind of the closed loop.

``make_controller(kind, env, settings) -> Adapter``; then at every control sample::

    action = adapter.act(obs)          # obs: the env's flat observation vector (numpy float64)
    info = adapter.learn_info          # what the last act() did (weights, E(k), innovations, ...)

Kinds
-----
``adm``      ADM-MPC (``torchmpc.controller.ADMMPC``) on every external generator, batched in ONE
             call: a farm of N turbines is one controller of batch N, one decentralised network
             per turbine (``per_generator_networks=True``), one shared model bank.
``bdm``      BDM-MPC (``torchmpc.controller.BDMMPC``), the same structure with Bayesian weights.
``pi``       The plant's built-in rotor-side PI (``envs/rsc_pi.py``): no external generator, the
             action is empty.
``avr-pss``  The plant's built-in synchronous-machine controls (AVR + PSS): as ``pi``.

Signals (``envs/env.py`` observation, machine base, pu). For a DFIG the MPC's outputs are
``y = [Ps, Qs]`` (measured), its references ``r = [Psref, Qsref]`` from the observation (the
paper's ``Psref = Pref - Pr`` with the plant's MPPT ``Pref(omega_r)``), held over the horizon, the
coupling input ``I_T = [Iq, Id]`` and the network feature ``slip = 1 - omega_r``. For an SG
(``y = [Pe, Qe]``, ``u = [Efd]``) the references are the bank's operating output at the case
dispatch (``BankInfo.y_op`` of the member nearest to slip 0, a regulator around the pre-fault
point) and the feature is ``1 - omega``.

One bank for all turbines of a farm: the bank is built for the first controlled generator
(``trainers.banks.build_bank``); the turbines of ``rps-farm`` are identical machines on a
symmetric collector, so their local blocks differ only through the network diagonal ``M_ii``
(by well under a percent): the per-turbine differences enter through the measured currents
(Eq. 23). Stated here because it is an approximation.

The settings are ``trainers.controller_settings``, the interface ``trainers.adapter``, the MPC
adapter (voltage-oriented frame, PLL, input bounds, guarded learning, sign matrix)
``trainers.mpc_adapter``, the move-weight procedure ``trainers.move_weight``; this module
re-exports their public names.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Optional

from .adapter import Adapter, BuiltinAdapter
from .controller_settings import (CONTROLLER_KINDS, DEFAULT_ETA, PLL_AUTO_MIN_DT, ControllerError,
                                  ControllerSettings, external_generators, resolve_pll_hz)
from .move_weight import step_time_constant, tune_move_weight
from .mpc_adapter import MPCAdapter

__all__ = ["ControllerSettings", "Adapter", "BuiltinAdapter", "MPCAdapter", "make_controller",
           "CONTROLLER_KINDS", "external_generators", "ControllerError", "DEFAULT_ETA", "PLL_AUTO_MIN_DT",
           "resolve_pll_hz", "step_time_constant", "tune_move_weight"]


def make_controller(kind: str, env, settings: Optional[ControllerSettings] = None, case=None) -> Adapter:
    """The adapter of ``kind`` for ``env`` (module docstring).

    Raises
    ------
    ControllerError
        Unknown kind, or an env whose external generators do not fit the kind.
    """
    if kind not in CONTROLLER_KINDS:
        raise ControllerError(f"unknown controller {kind!r}; expected one of {', '.join(CONTROLLER_KINDS)}")
    settings = replace(settings, kind=kind) if settings is not None else ControllerSettings(kind=kind)
    env = env.unwrapped     # the layout of a wrapped env (gymnasium wrappers) is its own
    if kind in ("pi", "avr-pss"):
        return BuiltinAdapter(kind, env)
    return MPCAdapter(kind, env, settings, case=case)
