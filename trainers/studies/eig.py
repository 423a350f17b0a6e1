"""The ``eig`` study: closed-loop dominant eigenvalues over slip for PI, BDM-MPC and ADM-MPC (Sec. 4.1).

The paper (Sec. 4.1, Fig. 4) plots the dominant eigenvalue pair of the renewable power system with
the rotor-side PI, BDM-MPC and ADM-MPC at the bank slips ``S = 0.2, 0.1, 0.01, -0.1, -0.2`` and
at ``S = -0.02`` (off the bank). This module computes the same quantities for our reconstruction
of the system (``rps``); the method, its choices and the results are written up in
``trainers/studies/eig.md``.

Method
------
**PI.** The plant with its built-in rotor-side PI (``envs/rsc_pi.py``) is continuous-time; its
whole-system state matrix is the numerical Jacobian ``linearize(case, slip=S).A_full`` and the
modes are those of ``envs.modal.modal_analysis``.

**BDM-MPC and ADM-MPC.** For *frozen model weights* ``w`` the controller is affine in the
measurements: the Kalman bank (Eq. 28) with the coupling terms of Eq. 23, the weighted
predictions (Eq. 29) and the unconstrained solution of Eq. 31 are all affine maps (the input
bounds of the trainer's controller are inactive near the operating point; this is checked, see
below). Its state is ``xi = [x_j(k|k) (n models x nxa), u(k-1) (nu), h_x,j(k) (n x nx)]`` and one
call of the real torch controller (``ADMMPC.step(..., learn=False, features=f*)`` /
``BDMMPC.step`` with its Bayesian weighting replaced by the frozen weights, float64) is::

    xi(k) = Phi xi(k-1) + Gam m(k) + c,        u(k) = S_u xi(k)

with ``m(k)`` the plant's flat measurement vector at sample ``k``. ``Phi``, ``Gam``, ``c`` are
obtained by central differences of that call (:func:`controller_affine_map`; exact up to rounding
for an affine map, and :func:`controller_affine_map` verifies the affinity at a random far point).

The plant with the DFIG external (``linearize(case, slip=S, external=[gen])``: ``dx/dt = A x +
B a``, ``m = C x + D a``) is discretised with a zero-order hold at the control sample ``Ts``
(``Ad = e^{A Ts}``, ``Bd = int_0^Ts e^{A s} ds B``, one matrix exponential of ``[[A, B], [0,
0]]``). Timing of the sampled loop (that of ``envs.env.RPSEnv`` and the trainer): the action
``a(k)`` is held over ``[k Ts, (k+1) Ts)``; the measurement at sample ``k`` is taken at the end
of the previous interval with the action then held, ``m(k) = C x(k) + D a(k-1)``; the controller
then computes ``a(k)``. With the closed-loop state ``z(k) = [x(k); xi(k-1)]`` (deviations from
the equilibrium) this gives::

    P  = Phi + Gam D S_u
    z(k+1) = [[Ad + Bd S_u Gam C,  Bd S_u P],
              [Gam C,              P       ]] z(k)

whose eigenvalues ``z`` map to ``s = ln(z)/Ts`` (``envs.modal.discrete_to_continuous``).

**The voltage-oriented frame (default, ``EigConfig.frame_feedback=True``).** The trainer does not
feed the plant's signals to the controller directly: ``trainers.mpc_adapter.MPCAdapter``
reconstructs at every sample the terminal-voltage angle from the local measurements (the inverse
of Eq. 3)::

    theta(m) = atan2(Id Ps - Iq Qs, Iq Ps + Id Qs),        phi = theta - theta_ref,

gives the controller the current ``i' = R(-phi) I_T`` and applies ``a = R(phi) u`` (``R(phi) =
[[cos, -sin], [sin, cos]]``, ``Ps, Qs`` and the references are rotation invariant). ``phi``
depends on ``m(k)`` with no memory (the held angle only matters where ``|Ps + j Qs| < 1e-3``), so
the whole map ``m(k) -> a(k)`` is, to first order at the equilibrium ``(xi*, m0)`` (``phi0 =
phi(m0)``; 0 with the default ``theta_ref``; ``J = [[0, -1], [1, 0]]``, ``dR(phi)/dphi = J
R(phi)``, ``g = dtheta/dm``, ``u* = S_sel xi*``)::

    di' = R(-phi0) dI_T - J R(-phi0) I_T0 g dm        (rotating the current)
    da  = R(phi0) du    + J R(phi0) u*    g dm        (rotating the input back)

so ``xi(k) = Phi xi(k-1) + Gam m(k) + c`` with ``Gam = Gam_c[:, y, r] + Gam_c[:, i] (R(-phi0)
E_i - J R(-phi0) I_T0 g)`` (``Gam_c``: the controller's own sensitivities) and the action has a
direct feedthrough::

    a(k) = S_u xi(k) + D_c m(k) + c_a,     S_u = R(phi0) S_sel,     D_c = J R(phi0) u* g.

:func:`adapter_linear_map` obtains ``Phi, Gam, S_u, D_c`` by central differences of
:class:`FrozenAdapter`, which calls the adapter's own ``_gather`` and ``_write_action`` around
the frozen controller step (so it is the trainer's map, not a copy of it); the closed forms above
are the test (``tests/test_eig_frame.py``). ``|D_c| = |u*| |g|`` with ``|g|`` about
``sqrt(2)/|I_T|`` (at ``Qs = 0``): on ``rps`` 0.51 at S = 0.1 (``u*`` 0.11 pu, ``|I_T|`` 0.31 pu),
1.24 at S = 0.2, 0.06 near S = 0 (trainers/studies/eig.md).

*Closed loop with the feedthrough.* Now ``a(k-1) = S_u xi(k-1) + D_c m(k-1)`` depends on the
previous measurement, so it is kept as a state: ``z(k) = [x(k); xi(k-1); a(k-1)]``. From
``m(k) = C x(k) + D a(k-1)``, ``xi(k) = Phi xi(k-1) + Gam m(k)``, ``a(k) = S_u xi(k) + D_c m(k) =
S_u Phi xi(k-1) + K m(k)`` with ``K = S_u Gam + D_c``, and ``x(k+1) = Ad x(k) + Bd a(k)``::

    z(k+1) = [[Ad + Bd K C,  Bd S_u Phi,  Bd K D],
              [Gam C,        Phi,         Gam D ],
              [K C,          S_u Phi,     K D   ]] z(k).

With ``D_c = 0`` the error ``e(k) = a(k-1) - S_u xi(k-1)`` obeys ``e(k+1) = a(k) - S_u xi(k) =
D_c m(k) = 0``: ``nu`` eigenvalues are 0 and on ``e = 0`` (substitute ``a(k-1) = S_u xi(k-1)``)
the matrix is the ``[x; xi(k-1)]`` form above, ``P = Phi + Gam D S_u``. ``frame_feedback=False``
keeps that form with the controller alone on plant-frame signals (the analysis before the frame
feedback was included; it is the adapter's map only when ``D_c`` and the ``Gam`` correction are
neglected, and in the right frame only for ``theta_ref`` = the operating angle). Every result
carries the other linearisation as ``other_linearisation``.

**References.** The MPC's set points ``r = [Psref, Qsref]`` are read from the measurements (the
trainer's adapter does so: ``Psref = Pref(omega_r) - Pr``, the paper's MPPT reference), so the
MPPT feedback through ``omega_r`` and the rotor power is part of the loop, as it is inside the PI
controller.

**Weights.** Each MPC is first run in closed loop on the nonlinear plant at the operating slip
(constant wind, ``envs.env.RPSEnv`` with the trainer's controller adapter
``trainers.controller_factory.make_controller``, from the adapter's bumpless start at the plant's
operating action) for ``settle_time`` seconds; the weights reached are then frozen:

* BDM-MPC: the Bayesian probabilities after the run (reference-data.md sec. 6 recursion, with its
  exact floor ``p <- (1 - n delta) p + delta``). At a noise-free steady state every member's
  innovation tends to zero (each filter has integrating torque and Qs disturbances), the
  likelihood factors tend to one and the floor mixing pulls the probabilities to the uniform
  distribution with rate ``n delta`` per step: the *limit* of the recursion at a steady operating
  point is the uniform weighting, whatever the slip. The run shows how close it got; the same
  controller is also analysed with the uniform weights (that limit) and with the linear slip
  prior (``per_slip[i]["weights_variants"]``).
* ADM-MPC: the network's weights after the run with online learning (Eq. 34-36), starting from
  the slip-prior initialisation the trainer uses (``init_weights_from_slip``). The network's
  inputs are then frozen at their last values (``features=`` of ``ADMMPC.step``), so the weights
  are constant; the network's sensitivity to its inputs (``dw/dy``) is deliberately excluded (the
  paper's "dominant eigenvalue analyses are based on the steady state", and the innovation
  magnitudes among its inputs are not differentiable at their steady value 0).

**Equilibrium.** :func:`controller_equilibrium` solves for the controller state that holds the
plant at its operating point with the operating action (residual at rounding level: offset-free);
the tests start their nonlinear ring-downs from it.

**Reference without rotor-side control.** ``per_slip[i]["rotor_voltage_held"]``: the modes of
the plant with the DFIG's rotor voltage held at its operating value (``A_full`` of the external
linearisation), also listed in the tables: what either controller has to do.

**Which mode is "dominant".** The paper does not define it. Primary rule (the project's,
``envs.modal``): the least-damped oscillatory mode with frequency in 0.1-3 Hz. Also reported: the
least-damped oscillatory mode overall, and the oscillatory mode in which the plant's DFIG states
(``<gen>.*``: rotor speed, E', converter, turbine) have the largest summed normalised
participation ("DFIG mode").

Public API
----------
``EigConfig``; ``run_eig(config, run_dir) -> metrics``; ``analyse_slip(config, slip) -> dict``;
``pi_modes(case, slip) -> ModalAnalysis``; ``discretise_plant(A, B, Ts) -> (Ad, Bd)``;
``controller_affine_map(ctrl, m0, index, weights=None, features=None) -> AffineMap``;
``adapter_linear_map(adapter, m0, a0, index, weights=None, features=None) -> (AffineMap,
residual)`` (with ``D_c``); ``closed_loop_matrix(Ad, Bd, C, D, amap) -> numpy.ndarray``;
``closed_loop_names(plant_names, amap, action_names)``; ``FrozenController(ctrl, index,
weights=, features=)`` (context manager; ``fc(xi, m) -> xi'``); ``FrozenAdapter(adapter, index,
weights=, features=)`` (context manager; ``fa(xi, m) -> (xi', a)``); ``controller_state(ctrl)``;
``controller_equilibrium(amap, m0, a0) -> (xi, residual)``; ``derived_case(case, sg_control,
folder)``; ``run_experiment(cfg, opts) -> [RunRecord]`` (registered as ``eig``); ``settle(kind, case, slip, ...) ->
SettleResult``; ``select_modes(ma, generator, band_hz) -> dict``; ``PAPER_FIG4``.

All of it is importable from here. The study is split by responsibility: this module holds the
configuration and the study (:func:`run_eig`, the CLI and experiment hooks);
:mod:`trainers.studies.eig_linear` the linear models (plant discretisation, frozen controller and
adapter maps, closed-loop matrix); :mod:`trainers.studies.eig_slip` one slip (settling run, mode
selection, :func:`analyse_slip`); :mod:`trainers.studies.eig_report` the tables, the figure and
the paper's numbers.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from envs.modal import ELECTROMECHANICAL_BAND_HZ

from .eig_linear import (AffineMap, EigStudyError, FrozenAdapter, FrozenController, adapter_linear_map,
                         closed_loop_matrix, closed_loop_names, controller_affine_map, controller_equilibrium,
                         controller_state, discretise_plant, measurement_index, pi_modes)
from .eig_report import LABELS, PAPER_FIG4, eig_table, frame_table, paper_row, plot_eigs
from .eig_slip import SettleResult, analyse_slip, one_torch_thread, select_modes, settle

__all__ = ["EigConfig", "AffineMap", "FrozenController", "FrozenAdapter", "adapter_linear_map", "closed_loop_names",
           "frame_table", "controller_state", "SettleResult", "PAPER_FIG4", "run_eig", "analyse_slip", "pi_modes",
           "discretise_plant", "controller_affine_map", "controller_equilibrium", "closed_loop_matrix", "settle", "select_modes",
           "measurement_index", "EigStudyError", "eig_table", "plot_eigs", "paper_row", "one_torch_thread"]


@dataclass(frozen=True)
class EigConfig:
    """Configuration of the ``eig`` study.

    Attributes
    ----------
    case : str
        Built-in case (``rps``).
    generator : str
        The DFIG whose controller is studied (``WF``, the aggregated farm of ``rps``).
    slips : tuple of float
        Operating slips of the table (bank slips and the paper's off-bank ``S = -0.02``).
    extra_slips : tuple of float
        Further slips for the plot only.
    controllers : tuple of str
        Subset of ``pi``, ``bdm``, ``adm``.
    control_dt : float
        Control sample ``Ts``, s (the bank is discretised at it). Default 10 ms, the ``mppt``
        experiment's default (``trainers.experiments.PlantConfig``); 1 ms is ``--set
        control_dt=0.001``.
    settle_time : float
        Length of the closed-loop run (nonlinear plant, constant wind) that gives the weights, s.
    band_hz : tuple of float
        Frequency band of the dominant mode, Hz.
    jacobian_step : float
        Central-difference step of the controller's affine map (pu; exact for an affine map).
    affine_tol : float
        Largest admitted relative error of the affine map at a far random point (checks that no
        bound or nonlinearity is active); beyond it :class:`EigStudyError`.
    settings : trainers.controller_settings.ControllerSettings
        The MPC settings (horizons, cost weights, learning rate, Bayesian parameters), those of
        the other experiments.
    sg_control : str or None
        None: the case as it is. ``"avr"``: a *sensitivity variant* with every synchronous
        machine's control set to AVR only (no PSS), written as ``case_<sg_control>.json`` into the
        run folder and used instead (not the paper's system: it shows whether the DFIG controller
        moves a weakly damped SG mode).
    frame_feedback : bool
        True (default): linearise the trainer's whole adapter map ``m(k) -> a(k)``, including the
        voltage-oriented frame's rotation and its dependence on the measurements
        (:func:`adapter_linear_map`, feedthrough ``D_c``). False: the controller alone on
        plant-frame signals (:func:`controller_affine_map`), the analysis before the frame
        feedback was included (valid only where the two frames coincide, i.e.
        ``settings.voltage_reference`` None). Each slip's result also carries the other
        linearisation under ``other_linearisation``.
    seed : int
        Seed in the run folder name (the study draws nothing at random except the fixed-seed
        affinity check).
    logdir : str
        Root of the run folders (``<logdir>/eig/<stamp>_<controllers>_s<seed>/``).
    """

    case: str = "rps"
    generator: str = "WF"
    slips: tuple[float, ...] = (0.2, 0.1, 0.01, -0.02, -0.1, -0.2)
    extra_slips: tuple[float, ...] = (0.15, 0.05, -0.05, -0.15)
    controllers: tuple[str, ...] = ("pi", "bdm", "adm")
    control_dt: float = 0.01
    settle_time: float = 2.0
    band_hz: tuple[float, float] = ELECTROMECHANICAL_BAND_HZ
    jacobian_step: float = 1e-5
    affine_tol: float = 1e-7
    settings: "ControllerSettings" = field(default_factory=lambda: _default_settings())
    sg_control: Optional[str] = None
    frame_feedback: bool = True
    seed: int = 0
    logdir: str = "runs"

    def __post_init__(self):
        bad = [c for c in self.controllers if c not in ("pi", "bdm", "adm")]
        if bad:
            raise ValueError(f"controllers: expected a subset of ('pi', 'bdm', 'adm'), got {list(self.controllers)}")
        for name in ("control_dt", "settle_time", "jacobian_step"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number, got {v!r}")
        if not self.slips:
            raise ValueError("slips: expected at least one operating slip")


def _default_settings():
    from trainers.controller_factory import ControllerSettings

    return ControllerSettings()


try:  # annotation for the config machinery (trainers.config resolves type hints)
    from trainers.controller_factory import ControllerSettings  # noqa: E402,F401
except ImportError:  # pragma: no cover - TRAIN's module is a hard dependency at run time
    ControllerSettings = object  # type: ignore


def derived_case_dict(case: str, sg_control: str) -> dict:
    """``case`` as a dictionary with every synchronous machine's ``control`` set to ``sg_control``."""
    from envs.case import load_case

    data = load_case(case).to_dict()
    for g in data["generators"]:
        if g.get("kind", "sg") == "sg":
            g["control"] = sg_control
    data["name"] = f"{data.get('name', case)}-{sg_control}"
    data["description"] = f"{data.get('description', '')} [eig study variant: SG control {sg_control}]"
    return data


def derived_case(case: str, sg_control: str, folder) -> Path:
    """Write :func:`derived_case_dict` as ``case_<sg_control>.json`` into ``folder``."""
    path = Path(folder) / f"case_{sg_control}.json"
    path.write_text(json.dumps(derived_case_dict(case, sg_control), indent=1))
    return path


def run_eig(config: Optional[EigConfig] = None, run_dir="runs/eig", *, logger=None, progress=None) -> dict:
    """Run the study; write ``metrics.json``, ``eig_table.md``, ``eig.png`` into ``run_dir``
    (:func:`validate` first: a bad configuration raises before ``run_dir`` is created).

    Parameters
    ----------
    config : EigConfig, optional
    run_dir : str or Path
        Output folder (created).
    logger : trainers.logger.RunLogger, optional
        If given: the tables as TensorBoard text (``eig/table_dominant``, ...), the figures as
        images, and ``metrics.json`` through it.
    progress : callable(str), optional
        Called with a short line after each slip.

    Returns
    -------
    dict
        ``metrics.json``: ``results[controller][slip]`` -> ``{"eigenvalue": [re, im], "damping",
        "frequency_hz"}`` of the dominant mode, the full per-slip analysis in ``per_slip``, the
        paper's numbers in ``paper``, the configuration and timing.
    """
    from trainers.config import to_dict

    cfg = validate(config or EigConfig(), out_dir=run_dir)
    out = Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.sg_control is not None:
        cfg = dataclasses.replace(cfg, case=str(derived_case(cfg.case, cfg.sg_control, out)), sg_control=None)
    t0 = time.perf_counter()
    slips = list(cfg.slips) + [s for s in cfg.extra_slips if s not in cfg.slips]
    per_slip = []
    for s in slips:
        r = analyse_slip(cfg, float(s))
        r["in_table"] = float(s) in [float(v) for v in cfg.slips]
        per_slip.append(r)
        if progress is not None:
            dom = {k: r[k]["dominant"] for k in cfg.controllers if k in r}
            progress(f"slip {s:+.3f}: " + "; ".join(
                f"{LABELS[k]} " + ("none" if d is None else f"{d['eigenvalue'][0]:.3f}{d['eigenvalue'][1]:+.3f}j "
                                   f"zeta {d['damping']:.4f}") for k, d in dom.items()))
    results = {}
    for k in cfg.controllers:
        results[k] = {}
        for r in per_slip:
            m = r[k]["dominant"]
            results[k][f"{r['slip']:+.3f}"] = None if m is None else {
                "eigenvalue": m["eigenvalue"], "damping": m["damping"], "frequency_hz": m["frequency_hz"]}
    table_rows = sorted([r for r in per_slip if r["in_table"]], key=lambda r: -r["slip"])
    all_rows = sorted(per_slip, key=lambda r: -r["slip"])
    rows_kinds = list(cfg.controllers) + (["rotor_voltage_held"] if any("rotor_voltage_held" in r for r in per_slip) else [])
    tables = {mode: eig_table(table_rows, rows_kinds, mode) for mode in ("dominant", "least_damped", "dfig")}
    lin = ("MPC linearised with the voltage-oriented frame's feedback (the trainer's whole adapter map)"
           if cfg.frame_feedback else "MPC linearised without the frame feedback (the controller alone)")
    md = ["# eig study: closed-loop modes over slip (paper Sec. 4.1, Fig. 4)", "",
          f"case `{cfg.case}`, generator `{cfg.generator}`, control sample {cfg.control_dt:g} s, weights after "
          f"{cfg.settle_time:g} s of closed loop at each slip; {lin} (method: trainers/studies/eig.md).", "",
          f"## Dominant mode (least-damped oscillatory mode in {cfg.band_hz[0]:g}-{cfg.band_hz[1]:g} Hz)", "",
          tables["dominant"], "", "## Least-damped oscillatory mode overall", "", tables["least_damped"], "",
          "## DFIG mode (largest participation of the DFIG's omega_r, E'q, E'd)", "", tables["dfig"], ""]
    if any(k in ("bdm", "adm") for k in cfg.controllers):
        tables["frame"] = frame_table(table_rows, cfg.controllers)
        md += ["## MPC modes with and without the voltage-oriented frame's feedback", "",
               f"The tables above use the {'whole adapter map (with' if cfg.frame_feedback else 'controller alone (without'} "
               "the rotation feedback); eigenvalue (damping ratio):", "", tables["frame"], ""]
    (out / "eig_table.md").write_text("\n".join(md))
    figs = {"eig": plot_eigs(all_rows, cfg.controllers, out / "eig.png", "dominant",
                             "dominant eigenvalue (0.1-3 Hz) over slip"),
            "eig_dfig": plot_eigs(all_rows, cfg.controllers, out / "eig_dfig.png", "dfig",
                                  "DFIG mode (largest omega_r, E' participation) over slip")}
    metrics = {
        "study": "eig",
        "config": to_dict(cfg),
        "results": results,
        "paper": {k: {f"{s:+.3f}": paper_row(k, s) for s in cfg.slips} for k in cfg.controllers},
        "per_slip": per_slip,
        "seconds": time.perf_counter() - t0,
    }
    import matplotlib.pyplot as plt

    if logger is not None:
        for mode, tab in tables.items():
            logger.text(f"eig/table_{mode}", tab)
        for name, fig in figs.items():
            logger.figure(f"eig/{name}", fig)
    from trainers.logger import jsonable

    (out / "metrics.json").write_text(json.dumps(jsonable(metrics), indent=1, sort_keys=True) + "\n")
    for fig in figs.values():
        plt.close(fig)
    return metrics


#: the controllers of the study (``--controller all``: every one)
CONTROLLERS = ("pi", "bdm", "adm")


def validate(cfg: EigConfig, opts=None, *, out_dir=None) -> EigConfig:
    """The checks of ``torchmpc run eig`` before any work (``trainers.validation``); writes nothing.

    Types (no NaN or infinity), the controllers (``opts.controllers``, ``--controller``: pi, bdm,
    adm, all; they replace ``cfg.controllers``), the case and ``generator`` (a DFIG of it), every
    slip on the MPPT characteristic, ``band_hz`` an increasing pair, ``affine_tol`` positive, the
    ``sg_control`` variant (a valid case), the MPC settings and ``logdir`` (writable, not a file).
    Returns the configuration the study runs.
    With ``out_dir`` (the study's own runner, :func:`run_eig`) that folder is checked
    instead of ``logdir``.
    """
    from trainers.config import ConfigError, check
    from trainers.validation import (check_case, check_name, check_number, check_study_output, check_settings,
                                     check_slip, expand_controllers)

    cfg = check(cfg)
    kinds = expand_controllers(getattr(opts, "controllers", ()) or (), default=cfg.controllers, every=CONTROLLERS)
    cfg = dataclasses.replace(cfg, controllers=kinds)
    case = check_case(cfg.case, "case")
    check_name("DFIG", cfg.generator, [case.generators[k].name for k in case.dfig_idx], "generator")
    for key in ("slips", "extra_slips"):
        for i, s in enumerate(getattr(cfg, key)):
            check_slip(s, f"{key}[{i}]")
    lo, hi = cfg.band_hz
    if not (0.0 <= lo < hi):
        raise ConfigError(f"band_hz: expected 0 <= low < high (Hz), got {list(cfg.band_hz)}")
    check_number(cfg.affine_tol, "affine_tol", minimum=0.0, low_open=True)
    if cfg.sg_control is not None:
        check_case(derived_case_dict(cfg.case, cfg.sg_control), "sg_control")
    check_settings(cfg.settings, case, "settings", [k for k in kinds if k != "pi"])
    check_study_output(cfg.logdir, out_dir)
    return cfg


def run_experiment(cfg: EigConfig, opts=None) -> list:
    """``torchmpc run eig``: one run folder ``<logdir>/eig/<stamp>_<controllers>_s<seed>/``.

    :func:`validate` first; ``opts.controllers`` (``--controller``; ``all`` = pi, bdm, adm)
    overrides ``cfg.controllers``. Writes ``config.json``, ``metrics.json``, ``eig_table.md``,
    ``eig.png``, ``eig_dfig.png`` and TensorBoard events (the tables as text, the figures as
    images). Returns ``[RunRecord]`` for the command line's summary.
    """
    from trainers.config import save_json
    from trainers.experiments import RunRecord
    from trainers.logger import RunLogger, run_dir

    cfg = validate(cfg, opts)
    label = "all" if set(cfg.controllers) == {"pi", "bdm", "adm"} else "-".join(cfg.controllers)
    folder = run_dir(cfg.logdir, "eig", label, cfg.seed)
    save_json(cfg, folder / "config.json")
    show = getattr(opts, "progress", None)
    import sys

    say = (lambda line: print(line, file=sys.stderr)) if (show or (show is None and sys.stderr.isatty())) else None
    with RunLogger(folder) as logger:
        from trainers.config import markdown_table

        logger.text("config", markdown_table(cfg))
        m = run_eig(cfg, folder, logger=logger, progress=say)
    head = {"seconds": m["seconds"]}
    for k in cfg.controllers:
        r = m["results"][k].get("-0.020") or next(iter(m["results"][k].values()))
        if r is not None:
            head[f"{k}_zeta"] = r["damping"]
    return [RunRecord(controller=label, run_dir=folder, metrics=head, summary=(folder / "eig_table.md").read_text())]


# Registration in TRAIN's registry (trainers/experiments.py imports this module from
# ``load_studies``; importing it directly registers it too).
from trainers.experiments import register  # noqa: E402  (the registry imports this module)

register("eig", "closed-loop dominant eigenvalues and damping over slip for PI, BDM-MPC, ADM-MPC "
         "(paper Sec. 4.1, Fig. 4)", EigConfig, run_experiment, validate)
