"""The eig study's linearisation with the adapter's PLL (``ControllerSettings.pll_hz``).

With the PLL the rotation uses the PLL's angle estimate, a controller state, so the action depends
on the state only: the feedthrough ``D_c`` vanishes and the PLL's two states join ``xi``. Claims:
``D_c`` ~ 0 (while it is O(1) without the PLL at the same point), and the one-step map of the
nonlinear sampled loop (plant by DOP853, the adapter's own map) equals the linear closed loop to
first order.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from trainers.studies import eig as E  # noqa: E402

SLIP = 0.1
TS = 0.01


@pytest.fixture(scope="module")
def setup():
    from envs.linearize import linearize

    with E.one_torch_thread():
        ext = linearize("rps", slip=SLIP, external=["WF"])
        idx = E.measurement_index(ext.measurement_names, "WF")
        # the plant's Ps reference: no reference-filter state, the PLL's two states alone
        s = dataclasses.replace(E.EigConfig(control_dt=TS).settings, pll_hz=None, ps_reference="raw")
        st = {"pll": E.settle("bdm", "rps", SLIP, "WF", TS, 0.2, dataclasses.replace(s, pll_hz=2.0)),
              "raw": E.settle("bdm", "rps", SLIP, "WF", TS, 0.2, s)}
    return ext, idx, st


def _maps(ext, idx, st, key):
    ad = st[key].adapter
    m0 = np.asarray(ext.y_full0, dtype=float)
    a0 = np.asarray(ext.action0, dtype=float)
    return E.adapter_linear_map(ad, m0, a0, idx, weights=st[key].weights)


def test_pll_removes_the_feedthrough_and_adds_two_states(setup):
    ext, idx, st = setup
    with E.one_torch_thread():
        (mp, res_p), (mr, _) = _maps(ext, idx, st, "pll"), _maps(ext, idx, st, "raw")
    assert res_p < 1e-8
    assert mp.Phi.shape[0] == mr.Phi.shape[0] + 2 and mp.names[-2:] == ("pll.theta", "pll.omega")
    assert np.abs(mr.D_c).max() > 0.1                 # the raw angle feeds m straight to a
    assert np.abs(mp.D_c).max() < 1e-6                # the PLL angle is a state


def test_one_step_of_the_nonlinear_loop_with_the_pll(setup):
    from ringdown import one_step_remainders

    ext, idx, st = setup
    with E.one_torch_thread():
        amap, _ = _maps(ext, idx, st, "pll")
        Ad, Bd = E.discretise_plant(ext.A_full, ext.B_full, TS)
        Acl = E.closed_loop_matrix(Ad, Bd, ext.C_full, ext.D_full, amap)
        with E.FrozenAdapter(st["pll"].adapter, idx, weights=st["pll"].weights) as fa:
            errs = one_step_remainders(fa, amap, {"pll": Acl}, SLIP, TS)["pll"]
    assert errs[1] < 1e-4 and 5.0 < errs[0] / errs[1] < 20.0, errs


def test_pll_stabilises_the_member_at_its_own_slip_and_the_nonlinear_loop_agrees():
    """The case that the raw-angle frame destabilises (tests/test_eig_frame.py: BDM-MPC at S = 0.2
    with all the weight on the S = 0.2 member, an unstable 11 Hz E' mode): with the 2 Hz PLL the
    linear closed loop is stable, and ``RPSEnv`` with the real ``adapter.act`` after a 1e-5 kick of
    E'q decays and follows the linear model."""
    from ringdown import single_member_loop

    r = single_member_loop(E, dataclasses.replace(E.EigConfig().settings, pll_hz=2.0), 0.2, 1e-5, 1.0, TS)
    ev, X, L = r["ev"], r["X"], r["L"]
    assert ev.real.max() < 1e-6, ev[np.argmax(ev.real)]          # stable (zeros: integrators)
    band = ev[(np.abs(ev.imag) / (2 * np.pi) > 5.0) & (np.abs(ev.imag) / (2 * np.pi) < 15.0)]
    assert band.size and band.real.max() < -1.0, band                # the E' modes damped
    assert np.abs(X[-10:]).max() < 0.3 * np.abs(X[:10]).max()     # it decays ...
    assert np.linalg.norm(X - L) / np.linalg.norm(L) < 0.05        # ... as the linear model says


def test_the_auto_rule_follows_the_measured_stability_at_1_and_10_ms():
    """``pll_hz="auto"``: the PLL at 10 ms, the raw angle at 1 ms. The measured basis: the
    single-member loop at S = -0.2 (all weight on the S = -0.2 member) is unstable with the raw
    angle at 10 ms (largest real part 0.83 1/s with the subtransient SGs), stable with the PLL at
    10 ms and with the raw angle at 1 ms (and, with the subtransient SGs, also with the PLL at
    1 ms)."""
    from ringdown import single_member_loop

    from trainers.controller_factory import resolve_pll_hz

    assert resolve_pll_hz("auto", 0.01) == 2.0 and resolve_pll_hz("auto", 0.001) is None
    assert resolve_pll_hz(None, 0.01) is None and resolve_pll_hz(5, 0.001) == 5.0
    # measured with the deadbeat move weight W_u = 0.1 (with the matched weight of tuning.md all
    # four loops are stable: trainers/tuning.md)
    base = dataclasses.replace(E.EigConfig().settings, W_u=(0.1, 0.1))
    growth = {}
    for pll in (2.0, None):
        for ts in (0.001, 0.01):
            ev = single_member_loop(E, dataclasses.replace(base, pll_hz=pll), -0.2, 1e-6, 2 * ts, ts)["ev"]
            growth[(pll, ts)] = float(ev.real.max())
    assert growth[(None, 0.01)] > 1e-6, growth
    assert growth[(None, 0.001)] < 1e-6 and growth[(2.0, 0.01)] < 1e-6 and growth[(2.0, 0.001)] < 1e-6, growth
