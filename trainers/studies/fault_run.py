"""One closed-loop fault simulation with a named controller (:func:`run_controlled`), the built-in
control's runs of many scenarios at once (:func:`run_builtin_batch`), and the controller kinds,
controlled generators and Eq. 38 settings they use.

Used by the ``fault`` study (:mod:`trainers.studies.fault`, whose docstring and ``fault.md`` give
the modelling choices) and by the ``cct`` study; every name is importable from
:mod:`trainers.studies.fault`.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np


def controlled_generator(case: Any) -> str:
    """The generator the studies' controllers drive in ``case`` (a name, path or Case): its first
    DFIG (the farm); in a case without one, its last SG (``cps``: SG3, the machine that replaced
    the farm)."""
    from envs.case import load_case

    c = load_case(case)
    if c.dfig_idx:
        return c.generators[c.dfig_idx[0]].name
    return c.generators[-1].name


def builtin_control(case: Any) -> str:
    """The plant's built-in control of :func:`controlled_generator`: ``"pi"`` (the rotor-side PI
    cascade) for a DFIG, ``"avr-pss"`` for an SG."""
    from envs.case import load_case

    return "pi" if load_case(case).dfig_idx else "avr-pss"


#: the MPC controllers of the studies: the trainer's adapter as configured (output tracking, Eq. 30),
#: the transient state regulator of Eq. 38 (:func:`state_regulator_settings`), and ``-trk38``: the
#: tracking objective on the Eq. 38 controller structure (for an SG: the speed-measuring bank, the
#: exciter's bounds, the 10 ms sample and long horizon; for a DFIG the same as the plain kind), so
#: the objective's own effect can be told apart from the structure's (cct.md)
MPC_KINDS = ("bdm", "adm", "bdm-eq38", "adm-eq38", "bdm-trk38", "adm-trk38")
#: the states Eq. 38 regulates, per machine kind (the paper's X_i = [d omega, d E'q, d E'd] of a DFIG;
#: an SG has no E'd in the one-axis model)
REGULATED_STATES = {"dfig": ("omega_r", "Eq", "Ed"), "sg": ("omega", "Eq")}
#: control sample of the SG state regulator (s) and the fraction of its electromechanical period
#: the prediction horizon covers (fault.md, "Eq. 38 objective")
SG_EQ38_CONTROL_DT = 0.01
SG_EQ38_HORIZON_PERIODS = 0.25
#: the documented rules for the scales of the Eq. 38 weights (fault.md)
EQ38_SCALES = ("baseline", "unit")


class ControllerUnavailable(RuntimeError):
    """A controller kind cannot be built here (e.g. the trainer's MPC adapters are not installed)."""


# --------------------------------------------------------------------------------------------
# one closed-loop simulation with a named controller
# --------------------------------------------------------------------------------------------
def _case_name(case: Any) -> str:
    return case if isinstance(case, str) else getattr(case, "name", str(case))


def split_kind(controller: str) -> tuple[str, str]:
    """``"adm-eq38"`` -> ``("adm", "eq38")``; ``"bdm-trk38"`` -> ``("bdm", "trk38")``;
    ``"adm"`` -> ``("adm", "tracking")``."""
    for suffix in ("eq38", "trk38"):
        if controller.endswith("-" + suffix):
            return controller[:-len(suffix) - 1], suffix
    return controller, "tracking"


def state_scales(traj, generator: str, states: Sequence[str]) -> tuple:
    """``max_t |x_i(t) - x_i(0)|`` of ``generator``'s ``states`` in ``traj`` (pu): the per-state scale
    of the Eq. 38 weights (:func:`state_regulator_settings`)."""
    out = []
    for n in states:
        x = traj.state(f"{generator}.{n}")
        d = float(np.max(np.abs(x - x[0])))
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"state scale of {generator}.{n}: expected a positive finite excursion in the "
                             f"baseline run, got {d!r}")
        out.append(d)
    return tuple(out)


def sg_horizon_steps(case, generator: str, dt: float, periods: float = SG_EQ38_HORIZON_PERIODS) -> int:
    """Prediction horizon (samples) covering ``periods`` of the SG's electromechanical mode.

    The mode is the oscillatory eigenvalue of the machine's full local model ``A1 + A2 M_ii``
    (``x = [delta, E'q, omega]``, the network seen through ``M_ii``: the swing against the rest
    of the system); ``Np = round(periods * 2 pi / |Im lambda| / dt)``.
    """
    from trainers.plant_banks import local_model

    b = local_model(case, None, generator).blocks
    lam = np.linalg.eigvals(b["A1"] + b["A2"] @ b["M_ii"])
    wd = float(np.max(np.abs(lam.imag)))
    if not wd > 0:
        raise ValueError(f"{generator}: its local model has no oscillatory mode; eigenvalues {lam}")
    return max(1, int(round(periods * 2.0 * math.pi / wd / dt)))


def state_regulator_settings(machine: str, scales: Sequence[float], base=None, *, x_indices: Sequence[int],
                             Np: int | None = None):
    """``ControllerSettings`` of the Eq. 38 state regulator (fault.md, "Eq. 38 objective").

    ``W_y = 0`` (the pure regulator), ``W_x,i = 1 / scale_i^2`` (Bryson's rule with each state's
    excursion under the baseline controller as its scale), ``W_u`` and everything else from
    ``base`` (default ``ControllerSettings()``: the move weights of the tracking MPC).
    ``x_indices`` are the regulated states' indices in the controller's bank.
    """
    from dataclasses import replace

    from trainers.controller_factory import ControllerSettings

    base = base if base is not None else ControllerSettings()
    ny = 3 if machine == "sg" else 2
    kw = dict(W_y=(0.0,) * ny, W_x=tuple(1.0 / float(d) ** 2 for d in scales), x_ref_states=tuple(int(i) for i in x_indices))
    if Np is not None:
        kw["Np"] = int(Np)
    return replace(base, **kw)


def capture_state_reference(adapter, obs) -> list:
    """Set the Eq. 38 reference to the controller's own pre-fault steady state; returns it.

    Unless already done, the adapter's warm start is run now on the steady-state observation
    ``obs`` (so ``act`` skips it; ``warm_start_s`` of filter-only steps), then ``x_ref = sum_j w_j
    S x_j(k|k)`` with ``w`` the weights the controller starts from (the slip prior mixed with 5 %
    uniform, what ADM's network is initialised to and BDM's probabilities are reset to with
    ``init_from_slip``; uniform otherwise). Why not the plant's ``x0``: each member estimates the
    state in its own model, so the weighted estimate at rest differs from the plant state (and
    from other members' ``x_op``); a reference other than the controller's own rest point would
    make it act before any fault (observed: a slow drift of Ps and E'd with ``x0`` as reference).
    """
    import torch

    from torchmpc.weighting import slip_prior

    ctrl, mpc = adapter.ctrl, adapter.ctrl.mpc
    if not adapter.warmed:
        adapter.warm_start(obs, int(round(adapter.settings.warm_start_s / adapter.dt)))
    adapter.observe(obs)
    n = ctrl.n
    if adapter.settings.init_from_slip and n > 1:
        w = 0.95 * slip_prior(adapter.observed_slip(), ctrl.bank.slips, "linear") + 0.05 / n
    else:
        w = torch.full((adapter.B, n), 1.0 / n, dtype=ctrl.bank.dtype)
    idx = [int(i) for i in adapter.settings.x_ref_states]
    x = ctrl.kalman.x_post[:, :, idx]                         # (B, n, ns)
    xr = torch.einsum("bn,bns->bs", w.to(x.dtype), x)
    mpc.set_state_reference(xr)
    return xr[0].tolist()


def _make_adapter(kind: str, env, controller_config=None):
    """The trainer's controller adapter for ``kind`` on ``env`` (``trainers.controller_factory``)."""
    try:
        from trainers.controller_factory import make_controller
    except ImportError as exc:  # the trainer's adapters are a separate part of the project
        raise ControllerUnavailable(f"controller {kind!r} needs trainers.controller_factory.make_controller, "
                                    f"which cannot be imported: {exc}") from exc
    from trainers.controller_factory import ControllerError

    base, objective = split_kind(kind)
    try:
        if objective in ("eq38", "trk38") and env.plant.gen_kinds[list(env.plant.gen_names).index(
                env.action_names[0].split(".")[0])] == "sg":
            from dataclasses import replace

            from trainers.controller_factory import ControllerSettings

            st = replace(controller_config or ControllerSettings(), kind=base, sg_model="speed", efd_limits="exciter")
            return make_controller(base, env, st)
        return make_controller(base, env, controller_config)
    except ControllerError as exc:  # e.g. no common plant-Jacobian sign pattern at this sample time
        raise ControllerUnavailable(f"controller {kind!r} cannot be built on this env: {exc}") from exc


def _without_protection(plant, stop_on_instability: bool) -> None:
    """Make this plant's termination test ignore the protection trip (``Plant.set_termination``).

    ``RPSEnv`` ends an episode on ``plant.termination_reason(x)``; the paper's fault runs do not
    model the protection. The model-validity check (a collapsed DC link: Eq. 37 divides by Vdc)
    stays and, if asked, loss of synchronism. Only this instance is changed.
    """
    plant.set_termination(protection=False, synchronism=stop_on_instability)


def run_builtin_batch(case: Any, controller: str, runs: Sequence[tuple], duration: float, *,
                      dt: float | None = None, stop_on_instability: bool = False, save_every: int = 1,
                      plants: dict | None = None, frt: bool = True) -> list:
    """:func:`run_controlled` of the built-in control ``controller`` (``pi`` / ``avr-pss``) for
    every ``(events, slip)`` of ``runs`` at once (``envs.plant_batch.simulate_batch``: one
    compiled call for all, each run's trajectory equal to its sequential one).

    One plant is built per distinct slip and shared (``Plant.with_events``); ``plants`` (a dict
    slip -> Plant) keeps them across calls (e.g. the evaluations of a bisection). Returns, per
    run, the trajectory (``meta["controller"]``, ``meta["frt"]`` set) or the exception its
    sequential run raises. ``frt``: every DFIG's fault ride-through in force, as in :func:`builtin_run`.
    """
    from envs.plant_batch import simulate_batch
    from envs.system import Plant

    from trainers.experiments import case_with_frt

    case = case_with_frt(case, frt)

    name = _case_name(case)
    expected = builtin_control(case)
    if controller != expected:
        raise ValueError(f"run_builtin_batch: expected the built-in control of case {name!r} "
                         f"({expected or 'pi or avr-pss'!r}), got {controller!r}")
    plants = {} if plants is None else plants
    scen = []
    for events, slip in runs:
        key = None if slip is None else float(slip)
        if key not in plants:
            plants[key] = Plant.from_case(case, slip=slip)
        scen.append(plants[key].with_events(events))
    out = simulate_batch(scen, duration, dt=dt, save_every=save_every, stop_on_instability=stop_on_instability)
    for traj in out:
        if not isinstance(traj, Exception):
            traj.meta["controller"] = controller
            traj.meta["frt"] = bool(frt)
    return out


def run_controlled(case: Any, controller: str, events: Sequence[Any], duration: float, *,
                   slip: float | None = None, generator: str | None = None, control_dt: float = 0.001,
                   dt: float | None = None, stop_on_instability: bool = False, controller_config=None,
                   save_every: int = 1, episode_runner: Callable | None = None,
                   state_scales_pu: Sequence[float] | None = None, frt: bool = True):
    """Simulate ``case`` under ``events`` with ``controller`` on its controlled generator.

    Parameters
    ----------
    case : str or Case
        ``rps`` (controlled generator ``WF``) or ``cps`` (``SG3``), or a case with ``generator``.
    controller : str
        ``pi`` / ``avr-pss``: the plant's built-in control (every generator keeps its own), run with
        :func:`envs.simulate.simulate` at the plant step. ``bdm`` / ``adm``: ``generator`` becomes
        external and the trainer's adapter drives it every ``control_dt`` in a closed loop over
        :class:`envs.env.RPSEnv` (the other generators keep their built-in control).
        ``bdm-eq38`` / ``adm-eq38``: the same controllers with the Eq. 38 state-regulator
        objective (:func:`state_regulator_settings`; fault.md): on a DFIG the trainer's adapter
        with ``W_y = 0`` and ``W_x`` on ``[omega_r, E'q, E'd]``; on an SG the speed-measuring,
        field-voltage-bounded adapter (``ControllerSettings(sg_model="speed", efd_limits="exciter")``) with ``W_x`` on
        ``[omega, E'q]``, a control sample of :data:`SG_EQ38_CONTROL_DT` (overriding
        ``control_dt``) and a horizon of :func:`sg_horizon_steps`. The regulated states'
        reference is the plant's pre-fault state.
    events : sequence
        Fault events (``envs.faults``).
    duration : float
        Simulated time, s.
    slip : float, optional
        DFIG operating slip (wind speed solved for, then held).
    generator : str, optional
        Generator the MPC drives (default :func:`controlled_generator`).
    control_dt, dt : float
        Control interval and plant step, s.
    stop_on_instability : bool
        Stop at loss of synchronism (SG rotor-angle spread > 180 deg).
    controller_config : optional
        Passed to ``make_controller``.
    save_every : int
        Recording decimation of the built-in path (plant steps).
    episode_runner : callable, optional
        ``episode_runner(env, adapter) -> iterable of (obs, info)`` after each step; default the
        trainer's closed loop ``trainers.loop.run_episode`` (recording through its ``on_step``).
    state_scales_pu : sequence of float, optional
        Eq. 38 variants: the per-state scales of the weights (``W_x,i = 1/scale_i^2``, in the
        order of :data:`REGULATED_STATES`); default: :func:`state_scales` of the built-in
        controller's run of the same ``events`` (the baseline's excursion of each state).
    frt : bool
        Every DFIG's fault ride-through in force (``trainers.experiments.case_with_frt``; the
        same plant for every controller, fault.md). False: the case as given.

    Returns
    -------
    envs.simulate.Trajectory
        Its ``summary()`` gives stability, minimum voltage, peak Vdc and the (not acted on)
        protection-trip time. ``meta["controller"]`` names the controller, ``meta["frt"]`` says
        whether the ride-through was in force; an MPC run also records ``meta["qp_fallbacks"]``
        (samples whose box QP found no KKT point and took the safe fallback, ``torchmpc.mpc``),
        ``meta["controller_error"]`` (the adapter's last error message, None if none) and
        ``meta["move_weight"]`` (``MPCAdapter.move_weight``: the W_u used and how it was chosen).

    Raises
    ------
    ControllerUnavailable
        ``bdm`` / ``adm`` without the trainer's adapters.
    ValueError
        Unknown controller.
    """
    from trainers.experiments import case_with_frt

    case = case_with_frt(case, frt)
    name = _case_name(case)
    if controller in ("pi", "avr-pss"):
        expected = builtin_control(case)
        if expected != controller:
            raise ValueError(f"controller {controller!r} is not the built-in control of case {name!r} "
                             f"(that is {expected!r})")
        return builtin_run(case, controller, events, duration, dt=dt, slip=slip, control_dt=control_dt,
                           stop_on_instability=stop_on_instability, save_every=save_every, frt=frt)
    if controller not in MPC_KINDS:
        raise ValueError(f"unknown controller {controller!r}; expected one of 'pi', 'avr-pss', "
                         + ", ".join(repr(k) for k in MPC_KINDS))
    gen = generator or controlled_generator(case)
    base_kind, objective = split_kind(controller)
    eq38 = {}
    if objective == "trk38":
        from dataclasses import replace

        from envs.system import Plant

        from trainers.controller_factory import ControllerSettings

        probe = Plant.from_case(case, slip=slip)
        if dict(zip(probe.gen_names, probe.gen_kinds))[gen] == "sg":
            control_dt = SG_EQ38_CONTROL_DT
            base = controller_config or ControllerSettings()
            controller_config = replace(base, W_y=tuple(base.W_y)[:2] + (0.0,),
                                        Np=sg_horizon_steps(case, gen, control_dt))
    if objective == "eq38":
        from envs.system import Plant

        from trainers.plant_banks import SG_MODELS

        probe = Plant.from_case(case, slip=slip)
        machine = dict(zip(probe.gen_names, probe.gen_kinds))[gen]
        states = REGULATED_STATES[machine]
        if state_scales_pu is None:
            builtin = {"dfig": "pi", "sg": "avr-pss"}[machine]
            ref = builtin_run(case, builtin, events, duration, dt=dt, slip=slip, control_dt=control_dt, frt=frt)
            state_scales_pu = state_scales(ref, gen, states)
        order = ("omega_r", "Eq", "Ed") if machine == "dfig" else SG_MODELS["speed"][0]
        Np = None
        if machine == "sg":
            control_dt = SG_EQ38_CONTROL_DT
            Np = sg_horizon_steps(case, gen, control_dt)
        controller_config = state_regulator_settings(machine, state_scales_pu, controller_config,
                                                     x_indices=[order.index(n) for n in states], Np=Np)
        eq38 = {"objective": "eq38", "regulated_states": list(states), "state_scales_pu": list(state_scales_pu),
                "W_x": list(controller_config.W_x), "W_y": list(controller_config.W_y),
                "W_u": list(controller_config.W_u), "Np": controller_config.Np, "Nu": controller_config.Nu}
    state = {}

    def build(clean):
        adapter = _make_adapter(controller, clean, controller_config)
        obs_clean, _ = clean.reset(seed=0)
        adapter.warm_start(obs_clean, int(round(adapter.settings.warm_start_s / adapter.dt)))
        if eq38:
            eq38["x_ref"] = capture_state_reference(adapter, obs_clean)
            eq38["W_u"] = list(adapter.move_weight["W_u"])
        state["adapter"] = adapter
        return adapter

    traj = _env_trajectory(case, controller, events, duration, control_dt, dt, slip, [gen], build,
                           stop_on_instability, episode_runner)
    adapter = state["adapter"]
    traj.meta.update({"frt": bool(frt), "qp_fallbacks": int(adapter.learn_info.get("qp_fallbacks", 0)),
                      "controller_error": adapter.last_error,
                      "move_weight": dict(getattr(adapter, "move_weight", {}) or {}),
                      **({"eq38": eq38} if eq38 else {})})
    return traj


def builtin_run(case: Any, controller: str, events: Sequence[Any], duration: float, *, dt: float | None = None,
                slip: float | None = None, control_dt: float = 0.001, stop_on_instability: bool = False,
                save_every: int = 1, frt: bool = True):
    """The plant's built-in control (``pi`` / ``avr-pss``) under ``events``: a ``Trajectory`` of
    :func:`envs.simulate.simulate` (the plant's one stepper, on which the crowbar and chopper of
    ``envs.frt`` switch), every DFIG's fault ride-through in force with ``frt``, recorded every
    ``save_every`` plant steps; the protection trip is reported, not acted on. ``control_dt`` is
    not used (the built-in controls are continuous)."""
    from envs.simulate import simulate

    from trainers.experiments import case_with_frt

    traj = simulate(case_with_frt(case, frt), events=events, duration=duration, dt=dt, slip=slip,
                    stop_on_instability=stop_on_instability, save_every=save_every)
    traj.meta["controller"] = controller
    traj.meta["frt"] = bool(frt)
    return traj


def _env_trajectory(case, controller, events, duration, control_dt, dt, slip, external, build_adapter,
                    stop_on_instability, episode_runner):
    """The closed loop over :class:`envs.env.RPSEnv` with the adapter ``build_adapter(clean_env)``
    (built on the same plant without the events), recorded every control sample: a ``Trajectory``."""
    from envs.env import RPSEnv
    from envs.simulate import Trajectory

    env = RPSEnv(case, events=events, duration=duration, control_dt=control_dt, dt=dt, slip=slip,
                 external=external, wind="constant")
    _without_protection(env.plant, stop_on_instability)
    plant = env.plant
    obs, info = env.reset(seed=0)  # the start (run_episode resets again: same state, constant wind)
    # The adapter is built and warm-started on the same plant WITHOUT the events: with a fault at
    # t = 0 (the cct study) the env's first observation is already the faulted one, and the
    # adapter would take its voltage-angle reference and run its filter warm start (documented
    # "on the first (steady-state) measurement") on it. With a later fault (the fault study) the
    # two first observations are identical, and so is everything that follows.
    clean = RPSEnv(case, events=[], duration=duration, control_dt=control_dt, dt=dt, slip=slip,
                   external=external, wind="constant")
    adapter = build_adapter(clean)
    ts, xs, obs_list = [info["t"]], [info["x"]], [obs]

    def on_step(k, t, o, action, inf):
        ts.append(inf["t"]); xs.append(inf["x"]); obs_list.append(np.array(o, dtype=float))

    if episode_runner is not None:
        for o, inf in episode_runner(env, adapter):
            on_step(None, inf["t"], o, None, inf)
    else:
        from trainers.loop import run_episode

        run_episode(env, adapter, None, seed=0, checkpoint_every_s=0.0, on_step=on_step)
    t = np.asarray(ts, dtype=float)
    x = np.asarray(xs, dtype=float)
    o = np.asarray(obs_list, dtype=float)
    meas = {g: {n: o[:, sl][:, k] for k, n in enumerate(plant.measurement_names[g])}
            for g, sl in env.observation_slices.items()}
    reason = plant.termination_reason(x[-1])
    return Trajectory(t=t, x=x, state_names=plant.layout.names, gen_names=plant.gen_names,
                      gen_kinds=plant.gen_kinds, measurements=meas,
                      wind_speed=np.repeat(np.asarray(plant.wind_speed, dtype=float)[None, :], t.size, axis=0),
                      switching_times=tuple(plant.switching_times),
                      completed=bool(abs(t[-1] - duration) <= 1e-9 * max(1.0, duration)),
                      meta={"dt_s": env.dt, "control_dt_s": control_dt, "vdc_trip_v": plant.vdc_trip_v,
                            "slip": [float(s) for s in plant.slip0], "controller": controller,
                            "wind_speed_ms": [float(v) for v in plant.wind_speed],
                            "stop_reason": reason})
