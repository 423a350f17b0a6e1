"""DC link (Eq. 37) and grid-side converter: steady state, energy balance, loop poles, protection."""
import math

from functools import partial

import numpy as np
import pytest

from envs.converter import (ConverterParams, converter_derivatives, converter_initialise,
                            dc_overvoltage, gsc_current, gsc_dc_power, gsc_power)
from envs.errors import CaseError
from numjac import central_jacobian

CP = ConverterParams()
V = np.array([1.01, -0.07])


num_jac = partial(central_jacobian, h=1e-7)


def test_h_dc_value_and_farm_invariance():
    # 0.5 * 0.01 F * 1150^2 V^2 / (1.5e6/0.9 VA)
    assert CP.h_dc == pytest.approx(0.5 * 0.01 * 1150 ** 2 / (1.5e6 / 0.9))
    assert CP.h_dc == pytest.approx(3.97e-3, rel=1e-3)
    farm = ConverterParams(c_farad=0.01 * 6, s_rated_mva=6 * 1.5 / 0.9)
    assert farm.h_dc == pytest.approx(CP.h_dc)


@pytest.mark.parametrize("pr", [-0.12, 0.0, 0.15])
@pytest.mark.parametrize("ff", [False, True])
def test_initialisation_is_a_steady_state(pr, ff):
    p = ConverterParams(feedforward=ff, q_current=0.05)
    z = converter_initialise(V, pr, p)
    assert np.max(np.abs(converter_derivatives(z, V, pr, p))) < 1e-10
    # energy balance: the DC side power equals the rotor power; the grid gets Pr minus choke loss
    assert gsc_dc_power(z, V, p) == pytest.approx(pr, abs=1e-12)
    ig = gsc_current(z)
    pc, qc = gsc_power(z, V)
    assert pc == pytest.approx(pr - p.r_choke * ig @ ig, abs=1e-12)
    # reactive current as commanded: Q = |V| i_r
    assert qc == pytest.approx(math.hypot(*V) * 0.05, abs=1e-12)


def test_dc_link_is_capacitor_energy_balance():
    """d(C V^2 / 2)/dt in SI equals (Pr - Pc) * S (W)."""
    z = converter_initialise(V, 0.1, CP) + np.array([0.05, 0.0, 0.0, 0.0])
    pr = 0.1
    dvdc_pu = converter_derivatives(z, V, pr, CP)[0]
    vdc_si = z[0] * CP.vdc_nom
    dE_dt = CP.c_farad * vdc_si * dvdc_pu * CP.vdc_nom            # C V dV/dt, W
    assert dE_dt == pytest.approx((pr - gsc_dc_power(z, V, CP)) * CP.s_rated_mva * 1e6, rel=1e-12)


def _loop_poles(p):
    z0 = converter_initialise(np.array([1.0, 0.0]), 0.1, p)
    A = num_jac(lambda z: converter_derivatives(z, np.array([1.0, 0.0]), 0.1, p), z0)
    return np.linalg.eigvals(A)


def test_dc_loop_design_poles():
    """With an (almost) instantaneous current loop the DC loop has exactly omega_n, zeta."""
    p = ConverterParams(t_current=1e-7, r_choke=0.0)
    ev = _loop_poles(p)
    slow = ev[np.abs(ev) < 1e3]
    assert slow.size == 2
    wn = math.sqrt(abs(np.prod(slow)))
    zeta = -slow.real.sum() / (2 * wn)
    assert wn == pytest.approx(p.dc_omega_n, rel=1e-4)
    assert zeta == pytest.approx(p.dc_zeta, rel=1e-4)
    # with the default 5 ms current loop: the poles are the roots of the third-order loop
    # 2 H_dc T s^3 + 2 H_dc s^2 + Kp s + Ki (current lag included), plus -1/T (reactive axis)
    p = ConverterParams(r_choke=0.0)
    ev = np.sort_complex(_loop_poles(p))
    ref = np.sort_complex(np.r_[np.roots([2 * p.h_dc * p.t_current, 2 * p.h_dc, p.kp, p.ki]),
                                -1 / p.t_current])
    assert np.allclose(ev, ref, rtol=1e-6)
    pair = ev[np.abs(ev.imag) > 1e-6]
    # documented in components.md: 48.8 rad/s, zeta 0.67 for the defaults
    assert abs(pair[0]) == pytest.approx(48.8, abs=0.1)
    assert -pair[0].real / abs(pair[0]) == pytest.approx(0.67, abs=0.01)


def test_protection_flag():
    z = np.array([1.0, 0.0, 0.0, 0.0])
    assert not dc_overvoltage(z, CP)
    assert not dc_overvoltage(z * (1900 / 1150), CP)     # exactly at the threshold: not tripped
    assert dc_overvoltage(z * (1901 / 1150), CP)
    zz = np.array([[1.0, 0, 0, 0], [1.7, 0, 0, 0]])
    assert list(dc_overvoltage(zz, CP)) == [False, True]


def test_bad_parameters_and_inputs():
    with pytest.raises(CaseError, match="c_farad"):
        ConverterParams(c_farad=-1.0)
    with pytest.raises(CaseError, match="t_current"):
        ConverterParams(t_current=float("nan"))
    with pytest.raises(ValueError, match="non-zero"):
        converter_initialise([0.0, 0.0], 0.1, CP)
    with pytest.raises(ValueError, match="pr"):
        converter_initialise(V, float("nan"), CP)


def test_float_and_batch_paths_agree():
    for ff in (False, True):
        p = ConverterParams(feedforward=ff, q_current=0.03)
        V2 = np.array([[1.0, 0.0], [0.98, -0.1], [1.03, 0.2]])
        PR = np.array([-0.1, 0.05, 0.2])
        Z = np.stack([converter_initialise(v, pr, p) for v, pr in zip(V2, PR)]) + 0.01
        D = converter_derivatives(Z, V2, PR, p)
        for k in range(3):
            for sl in (np.s_[k], np.s_[k:k + 1]):
                d = converter_derivatives(Z[sl], V2[sl], PR[sl], p)
                assert d.shape == D[sl].shape and np.allclose(d, D[sl], rtol=1e-14, atol=1e-14)
