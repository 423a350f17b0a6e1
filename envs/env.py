"""``RPSEnv``: the plant as a Gymnasium-shaped environment (no gymnasium dependency).

``reset(seed=None, options=None) -> (obs, info)`` and
``step(action) -> (obs, reward, terminated, truncated, info)``, as in ``gymnasium.Env``;
``envs.gym_env.RPSGymEnv`` is the same environment as a ``gymnasium.Env`` with its spaces,
registered as ``torchmpc/RPS-v0``. ``get_state()`` / ``set_state(state)`` save and restore the
dynamic state of an episode (checkpoints), ``unwrapped`` is the environment itself (as in
Gymnasium, so code given a wrapped or a bare environment reads its attributes the same way).

One environment step is one control interval ``control_dt``: the action is held (zero-order
hold) while the plant is integrated with RK4 at the plant step ``dt`` (``envs.integrate``),
stepping exactly onto every fault switching time inside the interval. The wind speed is held over
the control interval as well (a measured disturbance sampled at the control rate).

Observation (a flat float64 vector; ``env.observation_names`` names every entry and
``env.observation_slices[gen]`` gives one generator's block; ``env.split(obs)`` returns a dict):

=====================  =======================================================  =============
per DFIG               meaning                                                  unit
=====================  =======================================================  =============
``Ps``                 stator active power leaving the machine                  pu, machine base
``Qs``                 stator reactive power leaving the machine                pu, machine base
``Vt``                 terminal voltage magnitude                               pu
``Iq``, ``Id``         stator current, own [q, d] frame (generator convention)  pu, machine base
``omega_r``            rotor speed                                              pu of synchronous
``Vdc``                DC-link voltage                                          V
``Pref``               MPPT power reference ``Pref(omega_r)``                   pu, machine base
``Psref``              stator power reference ``Pref - Pr``                     pu, machine base
``Qsref``              stator reactive power reference                          pu, machine base
=====================  =======================================================  =============

=====================  =======================================================  =============
per SG                 meaning                                                  unit
=====================  =======================================================  =============
``Pe``, ``Qe``         electrical active / reactive power (Eq. 6)               pu, machine base
``Vt``                 terminal voltage magnitude                               pu
``Iq``, ``Id``         stator current in the rotor [q, d] frame                 pu, machine base
``omega``              rotor speed                                              pu
=====================  =======================================================  =============

Action (a flat float64 vector; ``env.action_names``; only the generators that are external,
i.e. whose case control is ``external`` or that are listed in ``external=[...]``; the others
keep their built-in control):

=========  ===============================================  ================
per DFIG   meaning                                          unit
=========  ===============================================  ================
``Vqr``    rotor voltage, q component                       pu, machine base
``Vdr``    rotor voltage, d component                       pu, machine base
=========  ===============================================  ================

=========  ===============================================  ================
per SG     meaning                                          unit
=========  ===============================================  ================
``Efd``    field voltage                                    pu
=========  ===============================================  ================

``info`` holds the true state ``x`` (with ``state_names``), the time ``t``, the disturbances
(``wind_speed`` per DFIG in m/s, ``fault_active``), ``angle_spread_deg`` and, when the episode
terminates, ``reason``. ``terminated`` is True on loss of synchronism (spread of the SG rotor
angles above 180 degrees), on a protection trip (DC-link voltage above the converter's trip
level, 1900 V) or when the state leaves the model's validity (DC-link voltage below 10 % of
nominal); these are checked after every plant step, so the episode stops at the first step that
meets one (``info["t"]`` is that time). ``truncated`` is True at the end of the scenario
(``duration``).

Reward: ``-sum over DFIGs of ((Ps - Psref)^2 + (Qs - Qsref)^2) - sum over SGs of
(100 (omega - 1))^2`` per step, a plain tracking cost so the environment is usable as is; pass
``reward_fn(obs_dict, info) -> float`` for another one.

Randomness: all of it (the turbulent wind) comes from the episode generator :attr:`RPSEnv.np_random`,
``numpy.random.default_rng(seed)`` created in :meth:`RPSEnv.reset` when a seed is given (the
stream of ``gymnasium.utils.seeding.np_random(seed)``).
"""
from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np

from envs.errors import ActionError

__all__ = ["RPSEnv"]


class RPSEnv:
    """The renewable power system as a Gymnasium-shaped environment.

    Parameters
    ----------
    case : str or Case
        Built-in case name (``"rps"``, ``"cps"``, ...) or a loaded case.
    events : sequence of fault events
        ``envs.faults.LineFault`` / ``BusFault`` objects (times in s from the episode start).
    duration : float
        Episode length, s; ``truncated`` becomes True when it is reached.
    control_dt : float
        Control interval (one ``step``), s.
    dt : float, optional
        Plant integration step, s (default: the plant's default, checked against its fastest mode).
    slip : float, optional
        Start every DFIG at this slip (the wind speed that gives it under MPPT is solved for).
    external : sequence of str, optional
        Generators driven by the action (default: those whose case control is ``external``).
    wind : {"constant", "turbulent"} or callable
        ``"constant"`` holds the initial wind speed; ``"turbulent"`` draws a seeded effective-wind
        series (``envs.wind``) around it in every ``reset``; a callable ``wind(t, rng) -> (n_dfig,)``
        array in m/s is sampled at the start of every control interval.
    reward_fn : callable, optional
        ``reward_fn(obs_dict, info) -> float``.
    plant : envs.system.Plant, optional
        Use this already-built plant (``case``, ``slip`` and ``external`` are then ignored; its
        events are replaced by ``events``).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, case: Any = "rps", events: Sequence[Any] = (), duration: float = 10.0,
                 control_dt: float = 0.01, dt: float | None = None, slip: float | None = None,
                 external: Sequence[str] | None = None, wind: str | Callable = "constant",
                 reward_fn: Callable[[dict, dict], float] | None = None, plant=None):
        from envs.system import Plant

        if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
            raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
        if not (isinstance(control_dt, (int, float)) and math.isfinite(control_dt) and control_dt > 0):
            raise ValueError(f"control_dt must be a positive number of seconds, got {control_dt!r}")
        if not (callable(wind) or wind in ("constant", "turbulent")):
            raise ValueError(f"wind must be 'constant', 'turbulent' or a callable, got {wind!r}")
        self.plant = plant if plant is not None else Plant.from_case(case, slip=slip, external=external)
        self.plant.set_events(events)
        self.duration = float(duration)
        self.control_dt = float(control_dt)
        self.dt = self.plant.checked_step(dt)
        self.wind_mode = wind
        self.reward_fn = reward_fn
        self.observation_names = self.plant.measurement_names_flat
        self.observation_slices = self.plant.measurement_slices
        self.action_names = self.plant.action_names
        self.action_shape = (len(self.action_names),)
        self._n_steps = int(math.ceil(self.duration / self.control_dt - 1e-9))
        # observation indices of the default reward, per generator in plant order:
        # DFIG (Ps, Psref, Qs, Qsref, None), SG (None, None, None, None, omega)
        idx = []
        sl, mn = self.observation_slices, self.plant.measurement_names
        for g, kind in zip(self.plant.gen_names, self.plant.gen_kinds):
            o, names = sl[g].start, mn[g]
            if kind == "dfig":
                idx.append(tuple(o + names.index(k) for k in ("Ps", "Psref", "Qs", "Qsref")) + (None,))
            else:
                idx.append((None, None, None, None, o + names.index("omega")))
        self._reward_idx = tuple(idx)
        self._np_random = np.random.default_rng()
        self._np_random_seed: int | None = None
        self._x = None
        self._k = 0
        self._time = 0.0
        self._done = True
        self._wind_fn: Callable[[float], np.ndarray] | None = None

    # ------------------------------------------------------------------ helpers
    def split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """One observation vector as ``{generator name: its block}``."""
        return {g: obs[s] for g, s in self.observation_slices.items()}

    @property
    def t(self) -> float:
        """The current time, s (where the last step stopped)."""
        return self._time

    @property
    def np_random(self) -> np.random.Generator:
        """The episode generator (the turbulent wind and a wind callable draw from it)."""
        return self._np_random

    @np_random.setter
    def np_random(self, value: np.random.Generator) -> None:
        if not isinstance(value, np.random.Generator):
            raise TypeError(f"np_random: expected a numpy.random.Generator, got {type(value).__name__}")
        self._np_random = value
        self._np_random_seed = None

    @property
    def unwrapped(self) -> "RPSEnv":
        """The environment itself (``gymnasium.Env.unwrapped``)."""
        return self

    def get_state(self) -> dict[str, Any]:
        """The dynamic state of the episode: the plant state ``x``, the step count ``k``, the time,
        whether the episode is over (``done``), the generator's state (``rng``) and the wind speed
        now. :meth:`set_state` restores it (checkpoints, ``trainers.loop``)."""
        if self._x is None:
            raise RuntimeError("call reset() before get_state()")
        return {"x": self._x.copy(), "k": int(self._k), "time": float(self._time), "done": bool(self._done),
                "rng": self._np_random.bit_generator.state,
                "wind_speed": np.array(self.plant.wind_speed, dtype=float)}

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from a :meth:`get_state` of this environment's scenario; call it after
        ``reset(seed=...)`` of the same seed (the wind series is rebuilt there)."""
        missing = [k for k in ("x", "k", "time", "done", "rng", "wind_speed") if k not in state]
        if missing:
            raise ValueError(f"set_state: expected the keys of get_state(), missing {missing}")
        x = np.array(state["x"], dtype=float)
        if x.shape != self.plant.x0.shape:
            raise ValueError(f"set_state: expected a state x of shape {self.plant.x0.shape}, got {x.shape}")
        if self._x is None:
            raise RuntimeError("call reset(seed=...) before set_state()")
        self._x = x
        self._k = int(state["k"])
        self._time = float(state["time"])
        self._done = bool(state["done"])
        self._np_random.bit_generator.state = state["rng"]
        self.plant.set_wind_speed(np.array(state["wind_speed"], dtype=float))

    def _check_action(self, action) -> np.ndarray:
        n = self.action_shape[0]
        if action is None:
            if n == 0:
                return np.zeros(0)
            raise ActionError(f"expected an action of shape ({n},) for {list(self.action_names)}, got None")
        return self.plant.check_action(action)

    def _info(self, reason: str | None = None) -> dict[str, Any]:
        t = self.t
        info = {
            "t": t,
            "x": self._x.copy(),
            "state_names": self.plant.layout.names,
            "wind_speed": np.array(self.plant.wind_speed, dtype=float),
            "fault_active": bool(self.plant.fault_active(t)),
            "angle_spread_deg": float(self.plant.angle_spread_deg(self._x)),
        }
        if reason is not None:
            info["reason"] = reason
        return info

    def _obs(self, action: np.ndarray | None) -> np.ndarray:
        return self.plant.measure_flat(self.t, self._x, action)

    def _reward(self, obs: np.ndarray, info: dict) -> float:
        if self.reward_fn is not None:
            return float(self.reward_fn(self.split(obs), info))
        # -(Ps - Psref)^2 - (Qs - Qsref)^2 per DFIG, -(100 (omega - 1))^2 per SG (indices precomputed)
        o = obs.tolist()
        r = 0.0
        for i_p, i_pr, i_q, i_qr, i_w in self._reward_idx:
            if i_w is None:
                r -= (o[i_p] - o[i_pr]) ** 2
                r -= (o[i_q] - o[i_qr]) ** 2
            else:
                r -= (100.0 * (o[i_w] - 1.0)) ** 2
        return r

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode at the plant's operating point.

        Parameters
        ----------
        seed : int, optional
            Seeds the episode's generator :attr:`np_random` (the turbulent wind). None keeps the
            generator the env holds (seeded from fresh entropy at construction).
        options : dict, optional
            ``{"x0": state vector}`` starts from another state (same layout).
        """
        if seed is not None:
            self._np_random = np.random.default_rng(seed)
            self._np_random_seed = seed
        x0 = self.plant.x0
        if options and "x0" in options:
            x0 = np.asarray(options["x0"], dtype=float)
            if x0.shape != self.plant.x0.shape or not np.all(np.isfinite(x0)):
                raise ValueError(f"options['x0'] must be a finite array of shape {self.plant.x0.shape}")
        self._x = np.array(x0, dtype=float)
        self._k = 0
        self._time = 0.0
        self._done = False
        v0 = np.array(self.plant.wind_speed0, dtype=float)
        if self.wind_mode == "constant":
            self._wind_fn = lambda t: v0
        elif self.wind_mode == "turbulent":
            self._wind_fn = self.plant.turbulent_wind(self.duration + self.control_dt, self._np_random)
        else:
            user = self.wind_mode
            rng = self._np_random
            self._wind_fn = lambda t: np.asarray(user(t, rng), dtype=float)
        self.plant.set_wind_speed(self._wind_fn(0.0))
        return self._obs(None), self._info()

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Advance one control interval with the action held."""
        if self._x is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode is over (terminated or truncated); call reset()")
        a = self._check_action(action)
        t0 = self._k * self.control_dt
        t1 = min((self._k + 1) * self.control_dt, self.duration)
        plant = self.plant
        plant.set_wind_speed(self._wind_fn(t0))
        u = a if a.size else None
        # the termination conditions are checked after every plant step (Plant.advance_reason), so an
        # episode ends at the first step that loses synchronism or trips, not only at the end of
        # the interval
        t, self._x, reason = plant.advance_reason(self._x, t0, t1, self.dt, u)
        self._time = t
        self._k += 1
        terminated = reason is not None
        truncated = (not terminated) and self._k >= self._n_steps
        self._done = terminated or truncated
        obs = self._obs(u)
        info = self._info(reason)
        return obs, self._reward(obs, info), terminated, truncated, info
