"""The ``fault`` study: mid-line three-phase faults with stepped resistance (paper Sec. 4.3, Case 1).

The paper (Sec. 4.3, Case 1, Figs. 6-7) applies three-phase ground faults "with ground resistance
decreasing step by step" in the middle of line L3-1 (DFIG at slip S = 0.1) and of line L1-1
(S = -0.02), cleared after 0.1 s, and overlays the DFIG's active power, DC-link voltage, terminal
voltage and transient EMF E' = [E'q, E'd] for ADM-MPC, BDM-MPC and the rotor-side PI controller.
The wind speed is held constant during the transient (the paper says so: the machine dynamics
are much faster than the wind's), and the DFIG protection is not modelled.

What this module runs, for every scenario (line, slip), fault resistance and controller:

* the case ``rps`` at the scenario's slip (``Plant.from_case(case, slip=S)``: the wind speed that
  gives that slip under MPPT is solved for and then held);
* a :class:`envs.faults.LineFault` at ``location`` (0.5 = mid-line) with resistance ``R`` (pu on
  100 MVA), on at ``t_on`` and cleared ``fault_duration`` later (the paper's fault is at
  ``t = 0+``; we start it at ``t_on = 0.1 s`` so the figures show the pre-fault steady state: the
  plant is at rest before it, so this only shifts the time axis);
* the controller: ``pi`` (the plant's built-in rotor-side PI, simulated by
  :func:`envs.simulate.simulate`), ``bdm`` / ``adm`` (the DFIG external, driven through the
  trainer's controller adapter ``trainers.controllers.make_controller`` in a closed loop over
  :class:`envs.env.RPSEnv`, see :func:`run_controlled`).

Protection: as in the paper, the DC-link over-voltage trip (1900 V) is *not acted on*; its first
crossing time is recorded (``protection_trip_time_s``). ``simulate`` never acts on it; for the
closed loop over ``RPSEnv`` (which terminates on a trip) :func:`run_controlled` replaces the
plant instance's termination test by one without the trip (loss of synchronism only when asked,
and the model-validity check, DC-link collapse, always).

Metrics (``metrics.json``, one entry per run in ``runs`` and the same numbers nested in
``table[scenario][controller][resistance]``):

``min_terminal_voltage_pu``
    the smallest DFIG terminal-voltage magnitude over the run (pu);
``eprime_excursion_pu``
    ``max_t |E'(t) - E'(0)|`` with ``E' = [E'q, E'd]`` the DFIG's transient EMF vector (pu,
    Euclidean norm of the vector difference: the paper's "sudden change of the transient
    electromotive force vector from its steady value");
``eprime_magnitude_excursion_pu``
    ``max_t | |E'(t)| - |E'(0)| |`` (pu), the excursion of the magnitude only;
``peak_vdc_v``
    the largest DC-link voltage (V);
``protection_trip_time_s``
    the first time Vdc exceeded the trip level (None if never; not acted on);
``min_any_terminal_voltage_pu``, ``max_angle_spread_deg``, ``completed``, ``stop_reason``,
``t_end_s`` (where the run ended: a run stops early when the DC link collapses, i.e. leaves the
converter model's validity, and its metrics then cover only the part before), ``wall_s``
(wall-clock seconds of the run).

Modelling choices and their reasons are in ``trainers/studies/fault.md``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

__all__ = [
    "FaultConfig",
    "FaultScenario",
    "ControllerUnavailable",
    "BUILTIN_CONTROL",
    "CONTROLLED_GENERATOR",
    "run_controlled",
    "fault_metrics",
    "run_fault",
    "cli_fault",
    "quick_config",
    "markdown_table",
    "plot_responses",
    "MPC_KINDS",
    "REGULATED_STATES",
    "split_kind",
    "state_scales",
    "state_regulator_settings",
    "sg_horizon_steps",
    "capture_state_reference",
]

#: the plant's built-in control of each built-in case's controlled generator
BUILTIN_CONTROL = {"rps": "pi", "rps-farm": "pi", "cps": "avr-pss"}
#: the generator that the MPC controllers drive in each built-in case (the farm, or SG3 that replaced it)
CONTROLLED_GENERATOR = {"rps": "WF", "cps": "SG3"}
#: controller names as printed in tables and figures
LABELS = {"pi": "PI", "avr-pss": "AVR+PSS", "bdm": "BDM-MPC", "adm": "ADM-MPC",
          "bdm-eq38": "BDM-MPC (Eq. 38)", "adm-eq38": "ADM-MPC (Eq. 38)",
          "bdm-trk38": "BDM-MPC (tracking, Eq. 38 structure)", "adm-trk38": "ADM-MPC (tracking, Eq. 38 structure)"}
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


@dataclass(frozen=True)
class FaultScenario:
    """One fault scenario of the paper's Case 1.

    Attributes
    ----------
    line : str
        The faulted line (a case line name).
    slip : float
        DFIG operating slip S (pu, ``S = 1 - omega_r``); the wind speed that gives it is held.
    """

    line: str = "L3-1"
    slip: float = 0.1

    @property
    def key(self) -> str:
        """A short name, e.g. ``L3-1_S+0.10``."""
        return f"{self.line}_S{self.slip:+.2f}"


@dataclass(frozen=True)
class FaultConfig:
    """Configuration of the fault study.

    Attributes
    ----------
    case : str
        Case name (``rps``).
    scenarios : tuple of (str, float)
        (line, slip) pairs; default the paper's L3-1 at S = 0.1 and L1-1 at S = -0.02
        (:attr:`scenario_list` gives them as :class:`FaultScenario`).
    resistances : tuple of float
        Fault resistances, pu on 100 MVA (1 pu = 529 ohm at 230 kV), stepped from high to bolted.
    location : float
        Fault location as a fraction of the line from its from-bus (0.5 = mid-line).
    t_on : float
        Fault-on time, s.
    fault_duration : float
        Time from fault on to clearing, s (the paper: 0.1 s).
    duration : float
        Simulated time of each run, s.
    controllers : tuple of str
        ``pi``, ``bdm``, ``adm`` (output tracking, the trainer's adapter as configured),
        ``bdm-eq38``, ``adm-eq38`` (the Eq. 38 state regulator, :func:`run_controlled`).
    eq38_scales : str
        Scales of the Eq. 38 state weights ``W_x,i = 1/scale_i^2`` (fault.md): ``"baseline"``
        (default) each state's largest excursion under the PI in the same fault; ``"unit"``
        1 pu for every state (the weight 1 pu^-2 of the outputs).
    control_dt : float
        Control interval of the MPC closed loop, s (the built-in PI is continuous).
    dt : float or None
        Plant RK4 step, s (None: the plant's default, 2 ms).
    figure_resistance : float or None
        Resistance whose responses are overlaid in the Fig. 6-7 analogues (None: the smallest
        resistance at which every controller's run completed, else the largest; fault.md).
    logdir : str
        Root of the run folder (``torchmpc run fault``: ``<logdir>/fault/<stamp>_<controllers>_s0``).
    """

    case: str = "rps"
    scenarios: tuple[tuple[str, float], ...] = (("L3-1", 0.1), ("L1-1", -0.02))
    resistances: tuple[float, ...] = (0.1, 0.05, 0.02, 0.01, 0.0)
    location: float = 0.5
    t_on: float = 0.1
    fault_duration: float = 0.1
    duration: float = 3.0
    controllers: tuple[str, ...] = ("pi", "bdm", "adm", "bdm-eq38", "adm-eq38")
    eq38_scales: str = "baseline"
    control_dt: float = 0.001
    dt: float | None = None
    figure_resistance: float | None = None
    logdir: str = "runs"

    def __post_init__(self):
        try:
            scen = tuple((str(line), float(slip)) for line, slip in self.scenarios)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"FaultConfig.scenarios: expected (line, slip) pairs, got {self.scenarios!r}") from exc
        if not scen or any(not math.isfinite(s) for _, s in scen):
            raise ValueError(f"FaultConfig.scenarios: expected at least one (line, finite slip) pair, got {self.scenarios!r}")
        object.__setattr__(self, "scenarios", scen)
        for name in ("t_on", "fault_duration", "duration", "control_dt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"FaultConfig.{name}: expected a finite number of seconds >= 0, got {v!r}")
        if self.duration <= self.t_on + self.fault_duration:
            raise ValueError(f"FaultConfig.duration ({self.duration} s) must exceed t_on + fault_duration "
                             f"({self.t_on + self.fault_duration} s)")
        if not self.resistances or any(not (isinstance(r, (int, float)) and math.isfinite(r) and r >= 0)
                                       for r in self.resistances):
            raise ValueError(f"FaultConfig.resistances: expected finite values >= 0 (pu), got {self.resistances!r}")
        object.__setattr__(self, "resistances", tuple(float(r) for r in self.resistances))
        object.__setattr__(self, "controllers", tuple(self.controllers))
        bad = [c for c in self.controllers if c not in ("pi",) + MPC_KINDS]
        if bad or not self.controllers:
            raise ValueError(f"FaultConfig.controllers: expected some of {('pi',) + MPC_KINDS}, got {self.controllers!r}")
        if self.eq38_scales not in EQ38_SCALES:
            raise ValueError(f"FaultConfig.eq38_scales: expected one of {EQ38_SCALES}, got {self.eq38_scales!r}")

    @property
    def scenario_list(self) -> tuple:
        """The scenarios as :class:`FaultScenario` objects."""
        return tuple(FaultScenario(line, slip) for line, slip in self.scenarios)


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
    from trainers.banks import local_model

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

    from trainers.controllers import ControllerSettings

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
    if not adapter._warm:
        adapter.warm_start(obs, int(round(adapter.settings.warm_start_s / adapter.dt)))
        adapter._warm = True
    adapter._gather(obs)
    n = ctrl.n
    if adapter.settings.init_from_slip and n > 1:
        w = 0.95 * slip_prior(adapter._ts.clone(), ctrl.bank.slips, "linear") + 0.05 / n
    else:
        w = torch.full((adapter.B, n), 1.0 / n, dtype=ctrl.bank.dtype)
    idx = [int(i) for i in adapter.settings.x_ref_states]
    x = ctrl.kalman.x_post[:, :, idx]                         # (B, n, ns)
    xr = torch.einsum("bn,bns->bs", w.to(x.dtype), x)
    mpc.set_state_reference(xr)
    return xr[0].tolist()


def _make_adapter(kind: str, env, controller_config=None):
    """The trainer's controller adapter for ``kind`` on ``env`` (``trainers.controllers``)."""
    try:
        from trainers.controllers import make_controller
    except ImportError as exc:  # the trainer's adapters are a separate part of the project
        raise ControllerUnavailable(f"controller {kind!r} needs trainers.controllers.make_controller, "
                                    f"which cannot be imported: {exc}") from exc
    from trainers.controllers import ControllerError

    base, objective = split_kind(kind)
    try:
        if objective in ("eq38", "trk38") and env.plant.gen_kinds[list(env.plant.gen_names).index(
                env.action_names[0].split(".")[0])] == "sg":
            from dataclasses import replace

            from trainers.controllers import ControllerSettings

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


def run_controlled(case: Any, controller: str, events: Sequence[Any], duration: float, *,
                   slip: float | None = None, generator: str | None = None, control_dt: float = 0.001,
                   dt: float | None = None, stop_on_instability: bool = False, controller_config=None,
                   save_every: int = 1, episode_runner: Callable | None = None,
                   state_scales_pu: Sequence[float] | None = None):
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
        Generator the MPC drives (default from :data:`CONTROLLED_GENERATOR`).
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

    Returns
    -------
    envs.simulate.Trajectory
        Its ``summary()`` gives stability, minimum voltage, peak Vdc and the (not acted on)
        protection-trip time. ``meta["controller"]`` names the controller.

    Raises
    ------
    ControllerUnavailable
        ``bdm`` / ``adm`` without the trainer's adapters.
    ValueError
        Unknown controller.
    """
    from envs.simulate import Trajectory, simulate

    name = _case_name(case)
    if controller in ("pi", "avr-pss"):
        expected = BUILTIN_CONTROL.get(name)
        if expected is not None and expected != controller:
            raise ValueError(f"controller {controller!r} is not the built-in control of case {name!r} "
                             f"(that is {expected!r})")
        traj = simulate(case, events=events, duration=duration, dt=dt, slip=slip,
                        stop_on_instability=stop_on_instability, save_every=save_every)
        traj.meta["controller"] = controller
        return traj
    if controller not in MPC_KINDS:
        raise ValueError(f"unknown controller {controller!r}; expected one of 'pi', 'avr-pss', "
                         + ", ".join(repr(k) for k in MPC_KINDS))
    from envs.env import RPSEnv

    gen = generator or CONTROLLED_GENERATOR.get(name)
    if gen is None:
        raise ValueError(f"case {name!r}: name the generator the MPC drives (generator=...)")
    base_kind, objective = split_kind(controller)
    eq38 = {}
    if objective == "trk38":
        from dataclasses import replace

        from envs.system import Plant

        from trainers.controllers import ControllerSettings

        probe = Plant.from_case(case, slip=slip)
        if dict(zip(probe.gen_names, probe.gen_kinds))[gen] == "sg":
            control_dt = SG_EQ38_CONTROL_DT
            base = controller_config or ControllerSettings()
            controller_config = replace(base, W_y=tuple(base.W_y)[:2] + (0.0,),
                                        Np=sg_horizon_steps(case, gen, control_dt))
    if objective == "eq38":
        from envs.system import Plant

        from trainers.banks import SG_MODELS

        probe = Plant.from_case(case, slip=slip)
        machine = dict(zip(probe.gen_names, probe.gen_kinds))[gen]
        states = REGULATED_STATES[machine]
        if state_scales_pu is None:
            builtin = {"dfig": "pi", "sg": "avr-pss"}[machine]
            ref = simulate(case, events=events, duration=duration, dt=dt, slip=slip, save_every=1)
            ref.meta["controller"] = builtin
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
    env = RPSEnv(case, events=events, duration=duration, control_dt=control_dt, dt=dt, slip=slip,
                 external=[gen], wind="constant")
    _without_protection(env.plant, stop_on_instability)
    plant = env.plant
    obs, info = env.reset(seed=0)  # the start (run_episode resets again: same state, constant wind)
    # The adapter is built and warm-started on the same plant WITHOUT the events: with a fault at
    # t = 0 (the cct study) the env's first observation is already the faulted one, and the
    # adapter would take its voltage-angle reference and run its filter warm start (documented
    # "on the first (steady-state) measurement") on it. With a later fault (the fault study) the
    # two first observations are identical, and so is everything that follows.
    clean = RPSEnv(case, events=[], duration=duration, control_dt=control_dt, dt=dt, slip=slip,
                   external=[gen], wind="constant")
    obs_clean, _ = clean.reset(seed=0)
    adapter = _make_adapter(controller, clean, controller_config)
    adapter.warm_start(obs_clean, int(round(adapter.settings.warm_start_s / adapter.dt)))
    adapter._warm = True
    if eq38:
        eq38["x_ref"] = capture_state_reference(adapter, obs_clean)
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
                            "stop_reason": reason, **({"eq38": eq38} if eq38 else {})})


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------
def _dfig_name(traj) -> str:
    for g, k in zip(traj.gen_names, traj.gen_kinds):
        if k == "dfig":
            return g
    raise ValueError("the fault study needs a case with a DFIG")


def fault_metrics(traj, generator: str | None = None) -> dict[str, Any]:
    """The documented per-run metrics of one fault run (see the module docstring).

    Parameters
    ----------
    traj : envs.simulate.Trajectory
    generator : str, optional
        The DFIG whose E', terminal voltage and Vdc are measured (default: the first DFIG).
    """
    g = generator or _dfig_name(traj)
    eq = traj.state(f"{g}.Eq")
    ed = traj.state(f"{g}.Ed")
    mag = np.hypot(eq, ed)
    s = traj.summary()
    vt = traj.measurements[g]["Vt"]
    vdc = traj.measurements[g]["Vdc"]
    return {
        "min_terminal_voltage_pu": float(np.min(vt)),
        "eprime_excursion_pu": float(np.max(np.hypot(eq - eq[0], ed - ed[0]))),
        "eprime_magnitude_excursion_pu": float(np.max(np.abs(mag - mag[0]))),
        "peak_vdc_v": float(np.max(vdc)),
        "protection_trip_time_s": s["protection_trip_time_s"],
        "min_any_terminal_voltage_pu": s["min_terminal_voltage_pu"],
        "max_angle_spread_deg": s["max_angle_spread_deg"],
        "completed": s["completed"],
        "stop_reason": s["stop_reason"],
        "t_end_s": s["t_end_s"],
        "eprime0_pu": [float(eq[0]), float(ed[0])],
    }


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------
_STYLE = {"adm-eq38": dict(ls="-", lw=1.4, color="C3"), "bdm-eq38": dict(ls=":", lw=1.6, color="C4"),
          "adm": dict(ls="-", lw=1.4, color="C0"), "bdm": dict(ls=":", lw=1.6, color="C1"),
          "pi": dict(ls="-.", lw=1.2, color="C2"), "avr-pss": dict(ls="-.", lw=1.2, color="C2")}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_responses(trajs: dict[str, Any], title: str, path: Path, generator: str | None = None, dpi: int = 70):
    """Fig. 6-7 analogue: P, Vdc, Vt, E'q, E'd, |E'| of the DFIG, one line per controller."""
    plt = _plt()
    fig, axes = plt.subplots(3, 2, figsize=(9, 7.2), sharex=True)
    panels = [("Ps", "(a) stator active power Ps (pu)"), ("Vdc", "(b) DC-link voltage (V)"),
              ("Vt", "(c) terminal voltage (pu)"), ("Eq", "(d) E'q (pu)"), ("Ed", "(d) E'd (pu)"),
              ("Emag", "(d) |E'| (pu)")]
    for kind, traj in trajs.items():
        g = generator or _dfig_name(traj)
        eq = traj.state(f"{g}.Eq")
        ed = traj.state(f"{g}.Ed")
        series = {"Ps": traj.measurements[g]["Ps"], "Vdc": traj.measurements[g]["Vdc"],
                  "Vt": traj.measurements[g]["Vt"], "Eq": eq, "Ed": ed, "Emag": np.hypot(eq, ed)}
        for ax, (key, lab) in zip(axes.flat, panels):
            ax.plot(traj.t, series[key], label=LABELS.get(kind, kind), **_STYLE.get(kind, {}))
            ax.set_title(lab, fontsize=9)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)", fontsize=8)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_metrics_vs_resistance(table: dict, scenario: str, path: Path, dpi: int = 70):
    """Minimum terminal voltage, E' excursion and peak Vdc against the fault resistance."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.2))
    keys = [("min_terminal_voltage_pu", "min DFIG terminal voltage (pu)"),
            ("eprime_excursion_pu", "max |E'(t) - E'(0)| (pu)"), ("peak_vdc_v", "peak Vdc (V)")]
    for kind, by_r in table.items():
        rs = sorted(float(r) for r in by_r)
        for ax, (k, lab) in zip(axes, keys):
            ax.plot(rs, [by_r[_rkey(r)][k] for r in rs], marker="o", label=LABELS.get(kind, kind),
                    **{kk: v for kk, v in _STYLE.get(kind, {}).items() if kk != "lw"})
            ax.set_title(lab, fontsize=9)
            ax.set_xlabel("fault resistance (pu on 100 MVA)", fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{scenario}: metrics against the fault resistance", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _rkey(r: float) -> str:
    return f"{float(r):g}"


# --------------------------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------------------------
def _figure_resistance(cfg: FaultConfig, trajs_by_r: dict) -> float | None:
    """The resistance whose responses are overlaid: ``cfg.figure_resistance`` if given, else the
    smallest resistance at which every controller's run completed (the most severe fault that
    still compares whole responses), else the largest one run."""
    if not trajs_by_r:
        return None
    if cfg.figure_resistance is not None:
        r = float(cfg.figure_resistance)
        return r if r in trajs_by_r else None
    n = max(len(d) for d in trajs_by_r.values())
    complete = [r for r, d in trajs_by_r.items() if len(d) == n and all(t.completed for t in d.values())]
    return min(complete) if complete else max(trajs_by_r)


def run_fault(config: FaultConfig | None = None, out_dir: str | Path = "runs/fault", *, logger=None,
              controller_config=None, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the fault study, write figures and ``metrics.json`` into ``out_dir``, return the metrics
    (:func:`validate` first: a bad configuration, e.g. an unknown line, raises before ``out_dir`` is
    created).

    A controller that cannot be built (:class:`ControllerUnavailable`) is recorded under
    ``not_run`` with the reason instead of stopping the study; a run that raises (a controller
    error mid-run, a plant error) is recorded under ``failed`` (scenario, controller,
    resistance, error) and the study goes on.

    Parameters
    ----------
    config : FaultConfig
    out_dir : path
        Folder for ``metrics.json``, ``fault_<scenario>.png`` and ``fault_<scenario>_metrics.png``.
    logger : trainers.logger.RunLogger, optional
        If given, the figures are also added to TensorBoard and the metrics written through it.
    controller_config : optional
        Passed to the MPC adapters.
    progress : callable, optional
        Called with a one-line message after each run.
    """
    from envs.faults import LineFault

    cfg = validate(config or FaultConfig(), out_dir=out_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs, table, not_run, figures, failed = [], {}, {}, [], []
    fig_rs = {}
    for sc in cfg.scenario_list:
        table[sc.key] = {}
        trajs_by_r: dict = {}
        for kind in cfg.controllers:
            for r in cfg.resistances:
                ev = LineFault(sc.line, cfg.location, float(r), t_on=cfg.t_on, t_clear=cfg.t_on + cfg.fault_duration)
                t0 = time.perf_counter()
                scales = (1.0,) * 3 if (cfg.eq38_scales == "unit" and kind.endswith("-eq38")) else None
                try:
                    traj = run_controlled(cfg.case, kind, [ev], cfg.duration, slip=sc.slip,
                                          control_dt=cfg.control_dt, dt=cfg.dt, controller_config=controller_config,
                                          state_scales_pu=scales)
                except ControllerUnavailable as exc:
                    not_run[kind] = str(exc)
                    break
                except Exception as exc:  # a controller or plant failure in one run: record it, go on
                    failed.append({"scenario": sc.key, "controller": kind, "resistance_pu": float(r),
                                   "error": f"{type(exc).__name__}: {exc}"})
                    if progress:
                        progress(f"fault {sc.key} {kind} R={r:g}: FAILED {type(exc).__name__}: {exc}")
                    continue
                wall = time.perf_counter() - t0
                m = fault_metrics(traj)
                m.update(scenario=sc.key, line=sc.line, slip=sc.slip, resistance_pu=float(r), controller=kind,
                         wall_s=wall)
                if "eq38" in traj.meta:
                    m["eq38"] = traj.meta["eq38"]
                runs.append(m)
                table[sc.key].setdefault(kind, {})[_rkey(r)] = m
                trajs_by_r.setdefault(float(r), {})[kind] = traj
                if progress:
                    progress(f"fault {sc.key} {kind} R={r:g}: min Vt {m['min_terminal_voltage_pu']:.3f} pu, "
                             f"E' exc {m['eprime_excursion_pu']:.3f} pu, peak Vdc {m['peak_vdc_v']:.0f} V "
                             f"({wall:.1f} s)")
        fig_r = _figure_resistance(cfg, trajs_by_r)
        if fig_r is not None:
            fig_rs[sc.key] = fig_r
            p = plot_responses(trajs_by_r[fig_r], f"fault mid-line {sc.line}, S = {sc.slip:g}, R = {fig_r:g} pu, "
                               f"cleared after {cfg.fault_duration:g} s", out / f"fault_{sc.key}.png")
            figures.append(p.name)
        del trajs_by_r
        if table[sc.key]:
            p = plot_metrics_vs_resistance(table[sc.key], sc.key, out / f"fault_{sc.key}_metrics.png")
            figures.append(p.name)
    from trainers.config import to_dict

    metrics = {"study": "fault", "config": to_dict(cfg), "figure_resistance_pu": fig_rs, "runs": runs,
               "table": table, "not_run": not_run, "failed": failed, "figures": figures,
               "units": {"min_terminal_voltage_pu": "pu", "eprime_excursion_pu": "pu", "peak_vdc_v": "V",
                         "resistance_pu": "pu on 100 MVA", "protection_trip_time_s": "s"}}
    if logger is not None:
        logger.write_json("metrics.json", metrics)
        plt = _plt()
        import matplotlib.image as mpimg

        for name in figures:
            fig, ax = plt.subplots(figsize=(9, 7))
            ax.imshow(mpimg.imread(out / name))
            ax.axis("off")
            logger.figure(f"fault/{name[:-4]}", fig)
    else:
        from trainers.logger import _jsonable
        import json

        (out / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2, sort_keys=True) + "\n")
    return metrics


def _end(m: dict) -> str:
    if m.get("completed", True):
        return "completed"
    reason = (m.get("stop_reason") or "stopped").split(":")[0]
    return f"stopped at {m.get('t_end_s', float('nan')):.3f} s ({reason})"


def markdown_table(metrics: dict) -> str:
    """The fault metrics as one markdown table (scenario, resistance, controller columns)."""
    lines = ["| scenario | R (pu) | controller | min Vt (pu) | max abs(E'-E'0) (pu) | max abs(abs(E')-abs(E'0)) (pu) "
             "| peak Vdc (V) | Vdc > 1900 V at (s) | end of run |", "|---|---|---|---|---|---|---|---|---|"]
    for m in metrics["runs"]:
        trip = m["protection_trip_time_s"]
        lines.append(f"| {m['scenario']} | {m['resistance_pu']:g} | {LABELS.get(m['controller'], m['controller'])} "
                     f"| {m['min_terminal_voltage_pu']:.3f} | {m['eprime_excursion_pu']:.3f} "
                     f"| {m['eprime_magnitude_excursion_pu']:.3f} | {m['peak_vdc_v']:.0f} "
                     f"| {'-' if trip is None else f'{trip:.3f}'} | {_end(m)} |")
    return "\n".join(lines)


def validate(cfg: FaultConfig, opts=None, *, out_dir=None) -> FaultConfig:
    """The checks of ``torchmpc run fault`` before any work (``trainers.validation``); writes nothing.

    Types (no NaN or infinity), the controllers (``opts.controllers``, ``--controller``: pi and
    :data:`MPC_KINDS`, ``all`` = ``cfg.controllers``; they replace ``cfg.controllers``), the case,
    every scenario's line (a line of the case, else the nearest and the list) and slip (on the
    MPPT characteristic), ``location`` in [0, 1], positive ``control_dt`` and ``dt``,
    ``figure_resistance`` one of ``resistances``, and ``logdir`` (writable, not a file). Returns
    the configuration the study runs.
    With ``out_dir`` (the study's own runner, :func:`run_fault`) that folder is checked
    instead of ``logdir``.
    """
    import dataclasses

    from trainers.config import ConfigError, check
    from trainers.validation import check_case, check_name, check_number, check_study_output, check_slip, \
        expand_controllers

    cfg = check(cfg)
    kinds = expand_controllers(getattr(opts, "controllers", ()) or (), default=cfg.controllers,
                               every=cfg.controllers, allowed=("pi",) + MPC_KINDS)
    cfg = dataclasses.replace(cfg, controllers=kinds)
    case = check_case(cfg.case, "case")
    for i, (line, slip) in enumerate(cfg.scenarios):
        check_name("line", line, case.line_names, f"scenarios[{i}][0]")
        check_slip(slip, f"scenarios[{i}][1]")
    check_number(cfg.location, "location", minimum=0.0, maximum=1.0)
    check_number(cfg.control_dt, "control_dt", minimum=0.0, low_open=True)
    check_number(cfg.dt, "dt", minimum=0.0, low_open=True, none=True)
    if cfg.figure_resistance is not None and float(cfg.figure_resistance) not in cfg.resistances:
        raise ConfigError(f"figure_resistance: expected null or one of resistances {list(cfg.resistances)}, "
                          f"got {cfg.figure_resistance!r}")
    check_study_output(cfg.logdir, out_dir)
    return cfg


def run_experiment(cfg: FaultConfig, opts=None) -> list:
    """``torchmpc run fault``: the study in one run folder; returns one ``RunRecord``.

    :func:`validate` first; ``opts.controllers`` (``--controller``) replaces ``cfg.controllers``
    (``all``: ``cfg.controllers``). The folder holds ``config.json``, ``metrics.json``, the figures
    and TensorBoard events with the configuration as text and the figures as images.
    """
    from trainers.config import markdown_table as cfg_table, save_json
    from trainers.experiments import RunRecord
    from trainers.logger import RunLogger, run_dir

    cfg = validate(cfg, opts)
    kinds = cfg.controllers
    folder = run_dir(cfg.logdir, "fault", "-".join(kinds), 0)
    with RunLogger(folder) as lg:
        save_json(cfg, folder / "config.json")
        lg.text("config", cfg_table(cfg))
        metrics = run_fault(cfg, folder, logger=lg)
        lg.text("fault/table", markdown_table(metrics))
    worst = min((r["min_terminal_voltage_pu"] for r in metrics["runs"]), default=None)
    return [RunRecord("-".join(kinds), folder, {"vt_min": worst, "runs": len(metrics["runs"]),
                                                "reason": None, "vdc_max_v": max((r["peak_vdc_v"] for r in metrics["runs"]), default=None)})]


def cli_fault(args) -> int:
    """Run the study from parsed arguments (``out``, ``quick``); returns an exit code."""
    cfg = FaultConfig()
    if getattr(args, "quick", False):
        cfg = quick_config()
    metrics = run_fault(cfg, getattr(args, "out", "runs/fault"), progress=print)
    print(markdown_table(metrics))
    return 0


def quick_config() -> FaultConfig:
    """A reduced study for tests and ``reproduce --quick``: 0.4 s runs, two resistances, PI, BDM-MPC,
    ADM-MPC and ADM-MPC (Eq. 38)."""
    return FaultConfig(resistances=(0.05, 0.02), duration=0.4, controllers=("pi", "bdm", "adm", "adm-eq38"))


# registered with the trainer's experiment registry (``torchmpc run fault`` / ``torchmpc list``)
try:
    from trainers.experiments import register as _register
except ImportError:  # pragma: no cover - the registry is part of the package
    _register = None
if _register is not None:
    _register("fault", "mid-line three-phase faults on L3-1 (S = 0.1) and L1-1 (S = -0.02) with stepped "
              "resistance, PI / BDM-MPC / ADM-MPC overlaid (paper Sec. 4.3, Figs. 6-7)", FaultConfig, run_experiment,
              validate)
