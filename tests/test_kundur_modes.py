"""The subtransient SG model against a published small-signal result: the three electromechanical
modes of Kundur's two-area system (built-in case ``kundur-2area``, constant field voltage and
mechanical power, constant-impedance loads) beside Kundur's Table E12.3 (Example 12.6).

Published (Kundur 1994, Example 12.6, Table E12.3, the rotor-angle modes with constant field
voltage; quoted in ``envs/cases/kundur.md``)::

    inter-area     -0.111 +- j3.43   (0.545 Hz, damping 0.032)
    area-1 local   -0.492 +- j6.82   (1.087 Hz, damping 0.072)
    area-2 local   -0.506 +- j7.02   (1.117 Hz, damping 0.072)

Tolerance. The book's machines have magnetic saturation; ours have none. Its size is measured
here, not assumed: the same case with each machine's mutual reactances Xad, Xaq scaled by its
incremental saturation factor ``Ksd(incr) = 1 / (1 + Bsat Asat exp(Bsat (psi_at - psi_T1)))``
at its own operating-point air-gap flux (Kundur's linearised treatment of saturation, Sec.
12.3; data Asat 0.015, Bsat 9.6, psi_T1 0.9 of Example 12.6), the leakage and rotor-circuit
reactances and resistances unchanged, so that X', X'', T'0 and T''0 follow. The tolerance on
each real and imaginary part is the shift that variant produces in that part, plus half a unit
in the last printed digit of the table (0.0005 on a real part, 0.005 on an imaginary part).
With total (not incremental) saturation factors every shift is smaller (``envs/cases/kundur.md``).

Result (``envs/cases/kundur.md``): the three frequencies and the inter-area damping agree within
that bound; the two local modes are better damped in our model (-0.576, -0.579) than in the
table (-0.492, -0.506), beyond the saturation bound and in the direction opposite to the one
saturation moves them: a reported discrepancy, kept as a strict xfail.
"""
import copy
import json
import math

import numpy as np
import pytest

from envs.case import CASES_DIR, load_case
from envs.constants import S_BASE
from envs.linearize import linearize
from envs.powerflow import solve_power_flow
from envs.sg import SGParams

PUBLISHED = {"inter-area": complex(-0.111, 3.43), "area-1 local": complex(-0.492, 6.82),
             "area-2 local": complex(-0.506, 7.02)}
"""Kundur 1994, Example 12.6, Table E12.3 (constant field voltage)."""
ROUNDING = complex(0.0005, 0.005)
"""Half a unit of the last printed digit of the table (real, imaginary)."""
ASAT, BSAT, PSI_T1 = 0.015, 9.6, 0.9
"""Kundur Example 12.6 saturation data (the same for the four machines)."""
AREA_1 = ("G1", "G2")


def _raw():
    with open(CASES_DIR / "kundur-2area.json", encoding="utf-8") as fh:
        return json.load(fh)


def electromechanical_modes(case):
    """``{name: eigenvalue}`` of the three modes in 0.3-3 Hz of the machine-only model
    ``A1 + A2 M`` (the case has no control states; ``torchmpc eig`` prints the same modes from
    the plant's numerical Jacobian): the one with the lowest frequency is the inter-area mode, the
    others are named by the area whose rotor speeds take the larger share of the mode."""
    model = linearize(case, full=False)
    ev, V = np.linalg.eig(model.A_sys)
    W = np.linalg.inv(V)
    names = model.state_names_machine
    band = [i for i in range(ev.size) if 2 * math.pi * 0.3 < ev[i].imag < 2 * math.pi * 3.0]
    assert len(band) == 3, ev
    band.sort(key=lambda i: ev[i].imag)
    out = {"inter-area": ev[band[0]]}
    for i in band[1:]:
        part = np.abs(V[:, i] * W[i, :])
        share = {g: sum(part[j] for j, n in enumerate(names) if n == f"{g}.omega") for g in ("G1", "G2", "G3", "G4")}
        area = 1 if share["G1"] + share["G2"] > share["G3"] + share["G4"] else 2
        key = f"area-{area} local"
        assert key not in out, (key, ev[band])
        out[key] = ev[i]
    return out


def _incremental_saturation(p: SGParams, k: float) -> dict:
    """Standard parameters of machine ``p`` with its mutual reactances ``Xad = Xd - Xl`` and
    ``Xaq = Xq - Xl`` scaled by ``k``; the rotor-circuit leakage reactances (Xfd, X1d; X1q, X2q)
    and resistances are those the unsaturated standard parameters define (the classical
    definitions, Kundur Sec. 4.2, which are the Sauer-Pai model's)."""
    xl = p.xl
    xad, xaq = p.xd - xl, p.xq - xl
    xfd = xad * (p.xdp - xl) / (p.xd - p.xdp)
    x1d = 1.0 / (1.0 / (p.xdpp - xl) - 1.0 / xad - 1.0 / xfd)
    x1q = xaq * (p.xqp - xl) / (p.xq - p.xqp)
    x2q = 1.0 / (1.0 / (p.xqpp - xl) - 1.0 / xaq - 1.0 / x1q)

    def par(a, b):
        return a * b / (a + b)

    ad, aq = k * xad, k * xaq
    return dict(xd=xl + ad, xq=xl + aq, xdp=xl + par(ad, xfd), xqp=xl + par(aq, x1q),
                xdpp=xl + 1.0 / (1.0 / ad + 1.0 / xfd + 1.0 / x1d),
                xqpp=xl + 1.0 / (1.0 / aq + 1.0 / x1q + 1.0 / x2q),
                td0p=p.td0p * (ad + xfd) / (xad + xfd), tq0p=p.tq0p * (aq + x1q) / (xaq + x1q),
                td0pp=p.td0pp * (x1d + par(ad, xfd)) / (x1d + par(xad, xfd)),
                tq0pp=p.tq0pp * (x2q + par(aq, x1q)) / (x2q + par(xaq, x1q)))


def saturated_case():
    """``kundur-2area`` with every machine at its incremental saturation factor (module
    docstring); the air-gap flux ``|V + (Ra + j Xl) I|`` from the case's power flow."""
    raw = _raw()
    case = load_case(raw)
    pf = solve_power_flow(case)
    d = copy.deepcopy(raw)
    for k, g in enumerate(case.generators):
        p = SGParams(**g.overrides("params"))
        v = complex(pf.V[case.gen_bus_idx[k]])
        i = (complex(pf.S_gen[k]) * S_BASE / g.mva / v).conjugate()
        psi_at = abs(v + complex(p.ra, p.xl) * i)
        psi_i = ASAT * math.exp(BSAT * (psi_at - PSI_T1))
        d["generators"][k]["params"] = {**d["generators"][k].get("params", {}),
                                        **_incremental_saturation(p, 1.0 / (1.0 + BSAT * psi_i))}
    return load_case(d)


@pytest.fixture(scope="module")
def modes():
    ours = electromechanical_modes(load_case("kundur-2area"))
    sat = electromechanical_modes(saturated_case())
    tol = {k: complex(abs(sat[k].real - ours[k].real) + ROUNDING.real,
                      abs(sat[k].imag - ours[k].imag) + ROUNDING.imag) for k in ours}
    return ours, tol


def test_saturation_variant_keeps_the_unsaturated_machine_when_k_is_one():
    """The parameter map of the saturation variant is the identity at k = 1 (the rotor-circuit
    reactances are recovered from the standard parameters exactly)."""
    p = SGParams()
    got = _incremental_saturation(p, 1.0)
    for name, value in got.items():
        assert value == pytest.approx(getattr(p, name), rel=1e-12), name


@pytest.mark.parametrize("mode", list(PUBLISHED))
def test_electromechanical_frequencies_match_kundur_table(modes, mode):
    ours, tol = modes
    assert abs(ours[mode].imag - PUBLISHED[mode].imag) <= tol[mode].imag, (ours[mode], PUBLISHED[mode], tol[mode])


def test_inter_area_damping_matches_kundur_table(modes):
    ours, tol = modes
    mode = "inter-area"
    assert abs(ours[mode].real - PUBLISHED[mode].real) <= tol[mode].real, (ours[mode], PUBLISHED[mode], tol[mode])


@pytest.mark.xfail(strict=True, reason="reported discrepancy (envs/cases/kundur.md): our local modes are "
                   "better damped (-0.576, -0.579) than Kundur's Table E12.3 (-0.492, -0.506), beyond "
                   "the saturation bound (0.059, 0.072)")
@pytest.mark.parametrize("mode", ["area-1 local", "area-2 local"])
def test_local_mode_damping_matches_kundur_table(modes, mode):
    ours, tol = modes
    assert abs(ours[mode].real - PUBLISHED[mode].real) <= tol[mode].real, (ours[mode], PUBLISHED[mode], tol[mode])


@pytest.mark.slow
def test_nonlinear_plant_ring_down_has_the_linear_modes():
    """The modes compared with the table (the analytic machine-only model of
    :func:`electromechanical_modes`) against the nonlinear plant: ``Plant.rhs`` (every machine,
    the network, the constant-admittance loads) started at ``x0 + eps Re(v)`` (v the eigenvector
    of one electromechanical mode of the plant's Jacobian, scaled to a unit largest rotor-angle
    entry, eps = 1e-3 rad) rings down in that mode alone; a matrix-pencil fit (the mode pair and
    a constant) of the largest-moving rotor speed over three periods gives the exponent.
    Tolerance as in ``test_sg_modes``: second order in the amplitude, ``100 eps^2`` relative to
    the damped frequency, on the frequency and on the decay rate (measured: 7e-5 at most)."""

    from scipy.integrate import solve_ivp

    from envs.modal import matrix_pencil
    from envs.system import Plant

    plant = Plant.from_case(load_case("kundur-2area"))
    a0 = np.asarray(plant.action0, dtype=float)
    names = list(plant.layout.names)
    analytic = list(electromechanical_modes(plant.case).values())
    ev, V = np.linalg.eig(plant.jacobian(plant.x0))
    band = [i for i in range(ev.size) if 2 * math.pi * 0.3 < ev[i].imag < 2 * math.pi * 3.0]
    assert len(band) == 3, ev
    eps = 1e-3
    for i in band:
        lam = min(analytic, key=lambda z: abs(z - ev[i]))
        v = V[:, i]
        k = max((j for j, n in enumerate(names) if n.endswith(".delta")), key=lambda j: abs(v[j]))
        v = v / v[k]
        jw = max((j for j, n in enumerate(names) if n.endswith(".omega")), key=lambda j: abs(v[j]))
        T = 3 * 2 * math.pi / lam.imag
        sol = solve_ivp(lambda t, x: plant.rhs(t, x, a0), (0.0, T), plant.x0 + eps * v.real, method="DOP853",
                        rtol=1e-10, atol=1e-12, dense_output=True)
        assert sol.success
        t = np.linspace(0.0, T, 601)
        fit = matrix_pencil(t, sol.sol(t)[jw] - 1.0, order=3)
        s = fit.s[fit.strongest()]
        assert abs(s.imag - lam.imag) < 100 * eps ** 2 * lam.imag, (names[jw], s, lam)
        assert abs(s.real - lam.real) < 100 * eps ** 2 * lam.imag, (names[jw], s, lam)
