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
``fixed``    BDM-MPC's structure with the weights held at the bank's uniform average
             (``BDMMPC.freeze_weights``): the multiple-model MPC without adaptation.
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
(``trainers.plant_banks.build_bank``); the turbines of ``rps-farm`` are identical machines on a
symmetric collector, so their local blocks differ only through the network diagonal ``M_ii``
(by well under a percent): the per-turbine differences enter through the measured currents
(Eq. 23). Stated here because it is an approximation.

The controllers are registered here (``trainers.registry.register_controller``; a new one is one
file and one registration, ``trainers/README.md``). The settings are
``trainers.controller_settings``, the interface ``trainers.adapter``, the MPC
adapter (voltage-oriented frame, PLL, input bounds, guarded learning, sign matrix)
``trainers.mpc_adapter``, the move-weight procedure ``trainers.move_weight``; this module
re-exports their public names.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Optional

from .adapter import Adapter, BuiltinAdapter
from .controller_settings import (DEFAULT_ETA, PLL_AUTO_MIN_DT, ControllerError, ControllerSettings,
                                  external_generators, resolve_pll_hz)
from .registry import controller, controller_names, register_controller

__all__ = ["ControllerSettings", "Adapter", "BuiltinAdapter", "MPCAdapter", "make_controller",
           "controller_names", "register_controller", "external_generators", "ControllerError", "DEFAULT_ETA",
           "PLL_AUTO_MIN_DT", "resolve_pll_hz", "step_time_constant", "tune_move_weight"]

_LAZY = {"MPCAdapter": "mpc_adapter", "step_time_constant": "move_weight", "tune_move_weight": "move_weight"}


def __getattr__(name: str):
    # the MPC adapter (torch) is imported when first used: the registry, the settings and the
    # command line's --help stay light
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__.rsplit('.', 1)[0]}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _mpc(kind: str, env, settings: ControllerSettings, case=None) -> Adapter:
    from .mpc_adapter import MPCAdapter

    return MPCAdapter(kind, env, settings, case=case)


def _builtin(kind: str, env, settings: ControllerSettings, case=None) -> Adapter:
    return BuiltinAdapter(kind, env)


register_controller("adm", label="ADM-MPC", machines=("dfig", "sg"),
                    description="adaptive multiple-model MPC: the weighting network learned online (Eq. 34-36)")(_mpc)
register_controller("bdm", label="BDM-MPC", machines=("dfig", "sg"),
                    description="multiple-model MPC with Bayesian model weights")(_mpc)
@register_controller("fixed", label="MMPC, fixed weights", machines=("dfig", "sg"),
                     description="the multiple-model MPC of BDM-MPC with the model weights held uniform (no adaptation)")
def _fixed(kind: str, env, settings: ControllerSettings, case=None) -> Adapter:
    """BDM-MPC's adapter with its weights frozen at the uniform average of the bank
    (``BDMMPC.freeze_weights``): the multiple-model MPC without adaptation."""
    import torch

    from .mpc_adapter import MPCAdapter

    adapter = MPCAdapter("bdm", env, replace(settings, kind="bdm"), case=case)
    n = adapter.n_models
    adapter.ctrl.freeze_weights(torch.full((n,), 1.0 / n, dtype=torch.float64))
    adapter.kind = kind
    return adapter


register_controller("pi", label="PI", machines=("dfig",), builtin=True,
                    description="the plant's built-in rotor-side PI (envs/rsc_pi.py)")(_builtin)
register_controller("avr-pss", label="AVR+PSS", machines=("sg",), builtin=True,
                    description="the plant's built-in synchronous-machine controls (AVR + PSS)")(_builtin)


def make_controller(kind: str, env, settings: Optional[ControllerSettings] = None, case=None) -> Adapter:
    """The adapter of ``kind`` for ``env`` (module docstring), built by the registered controller
    (``trainers.registry``).

    Raises
    ------
    ControllerError
        Unknown kind, or an env whose external generators do not fit the kind.
    """
    entry = controller(kind)
    settings = replace(settings, kind=kind) if settings is not None else ControllerSettings(kind=kind)
    env = env.unwrapped     # the layout of a wrapped env (gymnasium wrappers) is its own
    return entry.build(kind, env, settings, case)
