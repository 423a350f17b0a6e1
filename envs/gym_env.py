"""The plant as a ``gymnasium.Env``: :class:`RPSGymEnv`, registered as ``torchmpc/RPS-v0``.

Needs the optional extra ``gym`` (``gymnasium>=1.0``); ``envs`` and ``envs.env`` import without it.

:class:`RPSGymEnv` is :class:`envs.env.RPSEnv` (its observation, action, reward, ``info``,
termination and seeding, documented there) with the Gymnasium spaces:

``observation_space``
    ``Box(-inf, inf, (n_obs,), float64)``: the local measurements of every generator
    (``RPSEnv.observation_names``).
``action_space``
    ``Box(low, high, (n_action,), float64)`` over the external generators' inputs
    (``RPSEnv.action_names``), bounds from :func:`action_bounds`: a DFIG's rotor voltage
    components within the largest rotor voltage its converter can apply before the DC protection
    trips, ``k_vr vdc_trip`` (``envs.frt.rotor_voltage_max``, 0.79 pu at the defaults); an SG's
    field voltage within its exciter's ``[Efd_min, Efd_max]``. The environment applies any finite
    action; the bounds are the space agents sample from.

Importing this module registers ``torchmpc/RPS-v0`` (``gymnasium.make("torchmpc/RPS-v0")``, or
``gymnasium.make("envs.gym_env:torchmpc/RPS-v0")`` which imports it): the ``rps`` case with the
wind farm ``WF`` driven by the action (rotor voltage), the synchronous machines on their AVR, PSS
and governor, 10 ms control steps, a 10 s episode (``truncated`` at its end), turbulent wind drawn
from the episode's seed. Keyword arguments of ``gymnasium.make`` override these
(``gymnasium.make("torchmpc/RPS-v0", case="rps-farm", external=[...], duration=60.0)``); any
argument of :class:`envs.env.RPSEnv` is accepted.

``terminated`` is the plant's protection, loss of synchronism or model validity (``info["reason"]``
says which); ``truncated`` the end of ``duration``. Standard wrappers apply
(``gymnasium.wrappers.RecordEpisodeStatistics``, ``TimeLimit``, ...); the closed loop
``trainers.loop.run_episode`` runs through them (it uses ``reset``, ``step``, ``unwrapped`` and
``get_state``/``set_state`` only).
"""
from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from envs.env import RPSEnv

__all__ = ["RPSGymEnv", "ENV_ID", "DEFAULT_KWARGS", "action_bounds", "register"]

#: the registered id
ENV_ID = "torchmpc/RPS-v0"
#: the keyword arguments of the registered environment (module docstring)
DEFAULT_KWARGS: dict[str, Any] = {"case": "rps", "external": ("WF",), "duration": 10.0, "control_dt": 0.01,
                                  "wind": "turbulent"}


def action_bounds(plant) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` of the action space of ``plant`` (``envs.system.Plant``), one entry per
    ``plant.action_names`` (module docstring)."""
    from envs.frt import rotor_voltage_max

    dfig = {u.name: u for u in plant.dfig_units}
    sg = {u.name: u for u in plant.sg_units}
    low, high = [], []
    for name in plant.action_names:
        gen, var = name.rsplit(".", 1)
        if var in ("Vqr", "Vdr"):
            u = dfig[gen]
            v = float(rotor_voltage_max(u.cp.vdc_trip / u.cp.vdc_nom, u.frt))
            low.append(-v)
            high.append(v)
        elif var == "Efd":
            ep = sg[gen].ep
            low.append(float(ep.efd_min))
            high.append(float(ep.efd_max))
        else:  # pragma: no cover - the plant names no other input
            raise ValueError(f"action {name!r}: expected a Vqr, Vdr or Efd input")
    return np.array(low, dtype=np.float64), np.array(high, dtype=np.float64)


class RPSGymEnv(RPSEnv, gymnasium.Env):
    """:class:`envs.env.RPSEnv` as a ``gymnasium.Env`` (module docstring); the same arguments."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, *args, **kwargs):
        RPSEnv.__init__(self, *args, **kwargs)
        n_obs = len(self.observation_names)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float64)
        low, high = action_bounds(self.plant)
        self.action_space = spaces.Box(low, high, dtype=np.float64)


def register() -> None:
    """Register :data:`ENV_ID` (done on import; again is a no-op)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="envs.gym_env:RPSGymEnv", kwargs=dict(DEFAULT_KWARGS),
                           nondeterministic=False)


register()
