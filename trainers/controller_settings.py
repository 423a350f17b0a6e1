"""The controller settings of a run (``ControllerSettings``), the controller kinds and the
generators a controller drives (``trainers.controller_factory`` re-exports every name)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Optional, Union

from .config import FloatOrInf

__all__ = ["ControllerSettings", "ControllerError", "DEFAULT_ETA", "PLL_AUTO_MIN_DT", "SG_MOVE_WEIGHT", "resolve_pll_hz",
           "external_generators"]
#: the learning rate of ``ControllerSettings(eta=None)`` where no tuning sets it (pu^-2)
DEFAULT_ETA = 100.0
#: the move weight of an SG's MPC under ``ControllerSettings(W_u="matched")`` (pu^-2 of field voltage)
SG_MOVE_WEIGHT = 0.1


class ControllerError(ValueError):
    """Unknown controller kind or a controller that does not fit the environment."""


@dataclass(frozen=True)
class ControllerSettings:
    """Configuration of the controller of a run.

    Attributes
    ----------
    kind : str
        A registered controller (``trainers.registry``: ``adm``, ``bdm``, ``pi``, ``avr-pss`` and
        any registered by the user).
    generators : tuple of str
        Generators the MPC drives (external in the env). Empty: every DFIG of the case.
    bank_slips : tuple of float
        DFIG slips of the bank members (paper: 0.2, 0.1, 0.01, -0.1, -0.2).
    Np, Nu : int
        Prediction and control horizons, samples.
    W_y : tuple of float
        Output weights on [Ps, Qs] (pu^-2).
    W_u : "matched" or tuple of float
        Move weights on [dVqr, dVdr] (pu^-2). ``"matched"`` (default; DFIG): the weight, equal on
        both inputs, whose Ps step rise time at this control sample equals the rotor-side PI's
        outer power loop, ``1/alpha_o`` (``trainers.move_weight.matched_move_weight`` on the bank
        member nearest the operating slip; ``trainers/tuning.md``), so every DFIG controller has
        the same closed-loop speed of the power loop at every sample time. An SG has no PI power
        loop to match: ``"matched"`` gives it :data:`SG_MOVE_WEIGHT`. A tuple is used as it is.
    v_rotor_max : float
        Box bound on each rotor-voltage component (pu, stator referred); 0 or negative = none.
    eta : float or None
        Learning rate of Eq. 35 (pu^-2 of output error). None (default): not given; the ``mppt``
        experiment tunes it (``trainers.experiments.TuningConfig``), everything else uses
        :data:`DEFAULT_ETA`. A value given is used as it is (the tuning is skipped).
    alpha : float
        Momentum factor of Eq. 35 (dimensionless, 0 <= alpha < 1).
    path : str
        Gradient path (``torchmpc.learning``): paper, model, plant, full.
    n_hidden : int
        Hidden units of the weighting network.
    gain_kind : str
        Sign-matrix gain: auto, one_step, horizon, dc (``trainers.mpc_adapter``).
    bayes_K : float or None
        Convergence factor of the Bayesian weights (BDM-MPC), pu^-2; None (default) = each model's
        inverse innovation covariance ``S_j^-1`` (the Gaussian likelihood, ``torchmpc.controller``).
    bayes_delta : float
        Probability floor of the Bayesian weights (dimensionless).
    init_from_slip : bool
        Start from the slip prior (``torchmpc.weighting.slip_prior`` of the measured slip): ADM-MPC
        initialises its network so its weights at the start equal it; BDM-MPC starts its
        probabilities there (the same information for both; otherwise BDM starts uniform).
    grad_limit : float
        Largest admitted gradient norm of an online update (2-norm over all parameters); larger
        ones are skipped. inf = no limit.
    q_machine, q_disturbance, r_noise : float
        Kalman bank noise model (``torchmpc.estimation.NoiseModel``), pu^2 per step.
    warm_start_s : float
        Before the first step, run the Kalman bank alone for this many seconds of control samples
        on the first (steady-state) measurement with the input held at the plant's operating
        action: the filters (and their disturbance states) start converged at the operating
        point instead of at each member's own operating point (``trainers.mpc_adapter``). 0 = off.
    seed : int
        Seed of the network's initial parameters.
    W_x : tuple of float
        State-regulator weights of the MPC objective (paper Eq. 38, ``torchmpc.mpc``), one per
        entry of ``x_ref_states``, pu^-2. Empty (default): no state term.
    x_ref_states : tuple of int
        Indices into the bank's state of the regulated states, in the bank's state order (DFIG
        ``[omega_r, E'q, E'd]`` = 0, 1, 2; SG: ``trainers.plant_banks.SG_MODELS``); their reference
        defaults to the mean of the bank members' operating points
        (``ctrl.mpc.set_state_reference`` changes it).
    sg_model : str
        Synchronous machine only: the bank member's states and outputs
        (``trainers.plant_banks.SG_MODELS``): ``"electrical"`` (default; ``x = [E'q]``, ``y = [Pe, Qe]``),
        ``"speed"`` (``x = [E'q, omega]``, ``y = [Pe, Qe, omega]``: the measured rotor speed is
        gathered as a third output, with output weight 0 unless ``W_y`` has a third entry) or ``"full"`` (``x = [delta, E'q, omega]``; its filter DARE has
        no stabilising solution, ``trainers/plant_banks.py``).
    efd_limits : str
        Synchronous machine only: ``"exciter"`` (default) bounds the MPC's field voltage to the
        machine's own exciter limits ``Efd_min <= Efd <= Efd_max`` (``envs.sg_controls``: the
        limits the AVR baseline has); ``"none"``: unbounded.
    voltage_oriented : bool
        DFIG MPC in the frame of the measured terminal voltage (``trainers.mpc_adapter``); False = the
        plant's fixed [q, d] frame (which collapses in ``mppt`` when the
        phasors rotate).
    voltage_reference : float or None
        ``theta_ref`` (rad), the angle at which the controller frame holds the terminal voltage.
        None (default): the measured angle at the plant's operating point at construction (the
        controller frame is then the plant frame there).
        0.0: ``V_T`` on the q axis. The choice changes the ADM sign matrix and the box bounds
        (README "Running experiments").
    prior_width : float, "auto" or None
        ADM-MPC: temper the network's softmax with a Gaussian slip prior of this standard
        deviation (slip; ``torchmpc.controller.ControllerConfig.prior_width``; "auto" (default) =
        half the mean bank spacing, 0.05 for the default bank). None: the paper's network alone
        (README "Running experiments" has the runs that decided the default).
    pll_hz : float, "auto" or None
        Voltage-oriented frame only: track the reconstructed terminal-voltage angle with a
        type-2 phase-locked loop of this natural frequency (Hz, damping 1/sqrt 2) instead of using
        each sample's reconstruction directly (``trainers.mpc_adapter``). None: no PLL (the angle of the
        current sample, which feeds the measurement straight through to the action). ``"auto"``
        (default): 2 Hz at control samples of :data:`PLL_AUTO_MIN_DT` (3 ms) and longer, None at
        shorter ones. Measured at the two samples the project uses (README "Running
        experiments", eig study): at 10 ms the raw angle leaves ADM-MPC's loop unstable at
        S = -0.2 and the 2 Hz PLL stabilises every slip (1, 2, 5 Hz tried); at 1 ms it is the
        other way round (the PLL destabilises a 133 Hz mode at S = -0.2, the raw angle is stable
        at every slip). 3 ms is the geometric middle of the two, not a measured boundary.
    output_bound : float or None
        ADM-MPC: bound on the weighting network's own pre-softmax outputs, ``|net^O_l| < c``
        (``torchmpc.weighting.BPWeightingNetwork(output_bound=c)``), against the lock-out of the
        weights onto one model under turbulent wind (``trainers/studies/lockout.md``). None: the
        paper's unbounded network.
    rotor_current_limit_pu : float, "auto" or None
        DFIG MPC only, beyond the paper: the soft rotor-current constraint ``|i_r| <= limit`` (pu,
        machine base, stator referred) on the predicted rotor current of every prediction step
        (``trainers.plant_banks.rotor_current_constraint``: an inscribed octagon; ``torchmpc.mpc``,
        "Output constraints"). ``"auto"``: the RSC current limit of the plant's fault
        ride-through (``envs.frt.FRTParams.i_rotor_max``) when its FRT is enabled, else none.
        None (default): none. With the constraint the step runs the torch backend
        (``backend="compiled"`` raises), about 10x slower per step; at the FRT's limit (1.5 pu) it
        left the plant's rotor current in a B3-1 fault unchanged (torchmpc/README.md, "Output
        constraints"), hence off by default.
    ps_reference : str
        DFIG: the MPC's stator active-power reference. ``"pi"`` (default): formed as the
        rotor-side PI forms its own, ``Psref = Pref - Pr_f`` with the rotor power ``Pr`` through
        the PI's measurement filter (time constant ``RSCPIParams.t_pr``) discretised at the
        control sample (``trainers.mpc_adapter``, "Ps reference"). ``"raw"``: the plant's
        ``Psref = Pref - Pr`` of an external DFIG, with the unfiltered rotor power (which depends
        on the MPC's own last action).
    backend : str
        The MPC controllers' step, ADM-MPC and BDM-MPC alike (``torchmpc.controller.ControllerConfig.backend``): ``"auto"``
        (default: the compiled kernel where the configuration is supported, else torch),
        ``"compiled"`` or ``"torch"`` (the readable reference, computed by autograd).
    """

    kind: str = "adm"
    generators: tuple[str, ...] = ()
    bank_slips: tuple[float, ...] = (0.2, 0.1, 0.01, -0.1, -0.2)
    Np: int = 10
    Nu: int = 3
    W_y: tuple[float, ...] = (1.0, 1.0)
    W_u: Union[Literal["matched"], tuple[float, ...]] = "matched"
    v_rotor_max: float = 0.5
    eta: Optional[float] = None
    alpha: float = 0.5
    path: str = "paper"
    n_hidden: int = 8
    gain_kind: str = "auto"
    bayes_K: Optional[float] = None
    bayes_delta: float = 1e-3
    init_from_slip: bool = True
    grad_limit: FloatOrInf = 1e3
    q_machine: float = 1e-8
    q_disturbance: float = 1e-6
    r_noise: float = 1e-6
    warm_start_s: float = 2.0
    seed: int = 0
    W_x: tuple[float, ...] = ()
    x_ref_states: tuple[int, ...] = ()
    sg_model: str = "electrical"
    efd_limits: str = "exciter"
    voltage_oriented: bool = True
    voltage_reference: Optional[float] = None
    prior_width: Optional[object] = "auto"
    pll_hz: Optional[object] = "auto"
    output_bound: Optional[float] = 2.0
    rotor_current_limit_pu: Optional[object] = None
    ps_reference: str = "pi"
    backend: str = "auto"

    def __post_init__(self):
        from torchmpc.controller import BACKENDS

        if self.backend not in BACKENDS:
            raise ControllerError(f"backend: expected one of {', '.join(BACKENDS)}, got {self.backend!r}")
        from .registry import controller_names

        if self.kind not in controller_names():
            raise ControllerError(f"controller kind: expected one of {controller_names()}, got {self.kind!r}")
        if self.pll_hz is not None and self.pll_hz != "auto" and not (
                isinstance(self.pll_hz, (int, float)) and math.isfinite(self.pll_hz) and self.pll_hz > 0):
            raise ControllerError(f"pll_hz: expected None, 'auto' or a positive frequency in Hz, got {self.pll_hz!r}")
        if self.sg_model not in ("electrical", "speed", "full"):
            raise ControllerError(f"sg_model: expected electrical, speed or full, got {self.sg_model!r}")
        if self.efd_limits not in ("exciter", "none"):
            raise ControllerError(f"efd_limits: expected 'exciter' or 'none', got {self.efd_limits!r}")
        from torchmpc.weighting import check_output_bound

        try:
            check_output_bound(self.output_bound)
        except ValueError as exc:
            raise ControllerError(str(exc)) from None
        lim = self.rotor_current_limit_pu
        if lim is not None and lim != "auto" and not (
                isinstance(lim, (int, float)) and not isinstance(lim, bool) and math.isfinite(lim) and lim > 0):
            raise ControllerError(f"rotor_current_limit_pu: expected None, 'auto' or a positive current in pu, got {lim!r}")
        if self.ps_reference not in ("pi", "raw"):
            raise ControllerError(f"ps_reference: expected 'pi' or 'raw', got {self.ps_reference!r}")
        if isinstance(self.W_u, str) and self.W_u != "matched":
            raise ControllerError(f"W_u: expected 'matched' or a tuple of move weights, got {self.W_u!r}")
        if self.gain_kind not in ("auto", "one_step", "horizon", "dc"):
            raise ControllerError(f"gain_kind: expected auto, one_step, horizon or dc, got {self.gain_kind!r}")


#: ``pll_hz="auto"``: the PLL (2 Hz) at control samples of this length (s) and longer, none below
PLL_AUTO_MIN_DT = 0.003


def resolve_pll_hz(pll_hz, control_dt: float):
    """The PLL natural frequency (Hz) or None that ``ControllerSettings.pll_hz`` means at ``control_dt``."""
    if pll_hz == "auto":
        return 2.0 if control_dt >= PLL_AUTO_MIN_DT else None
    return None if pll_hz is None else float(pll_hz)


def external_generators(case, settings: ControllerSettings) -> list:
    """The generators the env must expose as actions for this controller (``external=``)."""
    from .registry import controller

    if controller(settings.kind).builtin:
        return []
    if settings.generators:
        return list(settings.generators)
    from envs.case import Case, load_case

    c = case if isinstance(case, Case) else load_case(case)
    names = [c.generators[k].name for k in c.dfig_idx]
    if not names:
        raise ControllerError(f"case {getattr(c, 'name', case)!r} has no DFIG; give settings.generators "
                              "(e.g. the synchronous machines) for an MPC")
    return names
