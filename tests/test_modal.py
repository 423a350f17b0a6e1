"""Modal analysis (envs/modal.py) on systems with known answers."""
import json
import math

import numpy as np
import pytest
import scipy.linalg

from envs.modal import (
    damping_ratio,
    discrete_to_continuous,
    format_table,
    frequency_hz,
    modal_analysis,
)


def second_order(wn, zeta):
    """x = [position, velocity] of x'' + 2 zeta wn x' + wn^2 x = 0."""
    return np.array([[0.0, 1.0], [-wn * wn, -2.0 * zeta * wn]])


@pytest.mark.parametrize("wn, zeta", [(2 * math.pi * 0.8, 0.05), (7.0, 0.3), (1.3, 0.9)])
def test_second_order_system_gives_back_wn_and_zeta(wn, zeta):
    ma = modal_analysis(second_order(wn, zeta), ["pos", "vel"])
    i = ma.oscillatory()[0]
    lam = ma.eigenvalues[i]
    # closed form: lambda = -zeta wn + j wn sqrt(1 - zeta^2)
    assert lam.real == pytest.approx(-zeta * wn, rel=1e-12)
    assert lam.imag == pytest.approx(wn * math.sqrt(1 - zeta**2), rel=1e-12)
    assert ma.damping[i] == pytest.approx(zeta, rel=1e-12)
    assert ma.frequency_hz[i] == pytest.approx(wn * math.sqrt(1 - zeta**2) / (2 * math.pi), rel=1e-12)
    assert abs(lam) == pytest.approx(wn, rel=1e-12)


def random_matrix(n, seed):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((n, n)) - 1.0 * np.eye(n)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_eigenvectors_and_participation_sum_to_one(seed):
    A = random_matrix(7, seed)
    ma = modal_analysis(A)
    # right and left eigenvectors satisfy their defining equations
    np.testing.assert_allclose(A @ ma.right, ma.right * ma.eigenvalues, atol=1e-10)
    np.testing.assert_allclose(ma.left @ A, ma.eigenvalues[:, None] * ma.left, atol=1e-10)
    np.testing.assert_allclose(ma.left @ ma.right, np.eye(7), atol=1e-10)
    np.testing.assert_allclose(ma.participation.sum(axis=0), np.ones(7), atol=1e-10)
    np.testing.assert_allclose(ma.participation_abs.sum(axis=0), np.ones(7), atol=1e-12)
    # eigenvalues agree with an independent solver
    ref = np.sort_complex(scipy.linalg.eigvals(A))
    np.testing.assert_allclose(np.sort_complex(ma.eigenvalues), ref, atol=1e-10)


def test_participation_is_eigenvalue_sensitivity_to_the_diagonal():
    """p_ki = d lambda_i / d A_kk (independent check by finite differences)."""
    rng = np.random.default_rng(5)
    lam_true = np.array([-0.5 + 6j, -0.5 - 6j, -1.0 + 2j, -1.0 - 2j, -3.0, -7.0])
    # real matrix with these (well separated) eigenvalues: real block form, random similarity
    D = scipy.linalg.block_diag([[-0.5, 6.0], [-6.0, -0.5]], [[-1.0, 2.0], [-2.0, -1.0]], [[-3.0]], [[-7.0]])
    S = rng.standard_normal((6, 6)) + 3 * np.eye(6)
    A = S @ D @ np.linalg.inv(S)
    ma = modal_analysis(A)
    np.testing.assert_allclose(np.sort_complex(ma.eigenvalues), np.sort_complex(lam_true), atol=1e-9)
    eps = 1e-6
    for k in range(6):
        Ap, Am = A.copy(), A.copy()
        Ap[k, k] += eps
        Am[k, k] -= eps
        lp, lm = scipy.linalg.eigvals(Ap), scipy.linalg.eigvals(Am)
        for i, lam in enumerate(ma.eigenvalues):
            sens = (lp[np.argmin(np.abs(lp - lam))] - lm[np.argmin(np.abs(lm - lam))]) / (2 * eps)
            assert sens == pytest.approx(ma.participation[k, i], abs=1e-6 * max(1.0, abs(sens)))


def test_participation_names_the_right_states():
    """Two decoupled oscillators: each mode belongs entirely to its own pair of states."""
    A = scipy.linalg.block_diag(second_order(3.0, 0.1), second_order(10.0, 0.4), [[-5.0]])
    ma = modal_analysis(A, ["a_pos", "a_vel", "b_pos", "b_vel", "c"])
    dom = ma.dominant(band_hz=None)
    assert dom.frequency_hz == pytest.approx(3.0 * math.sqrt(1 - 0.01) / (2 * math.pi))
    assert {n for n, _ in dom.participation[:2]} == {"a_pos", "a_vel"}
    assert sum(p for _, p in dom.participation) == pytest.approx(1.0)
    i = ma.oscillatory()[1] if ma.oscillatory()[0] == dom.index else ma.oscillatory()[0]
    assert ma.participation_abs[:2, i] == pytest.approx([0.0, 0.0], abs=1e-12)


def test_dominant_mode_respects_the_band():
    # a 0.05 Hz poorly damped mode (outside the default band), a 1 Hz mode, a 5 Hz mode
    A = scipy.linalg.block_diag(
        second_order(2 * math.pi * 0.05, 0.01),
        second_order(2 * math.pi * 1.0, 0.08),
        second_order(2 * math.pi * 5.0, 0.02),
    )
    ma = modal_analysis(A)
    assert ma.dominant().damping == pytest.approx(0.08)
    assert ma.dominant(band_hz=None).damping == pytest.approx(0.01)
    assert ma.dominant(band_hz=(3.0, 10.0)).damping == pytest.approx(0.02)
    assert ma.dominant(band_hz=(10.0, 20.0)) is None
    with pytest.raises(ValueError, match="band_hz"):
        ma.dominant(band_hz=(3.0, 1.0))


def test_damping_and_frequency_helpers():
    lam = np.array([-1 + 2j, 0.5 + 1j, -3.0, 0.0])
    z = damping_ratio(lam)
    assert z[0] == pytest.approx(1 / math.sqrt(5))
    assert z[1] < 0
    assert z[2] == pytest.approx(1.0)
    assert math.isnan(z[3])
    assert frequency_hz(lam)[0] == pytest.approx(2 / (2 * math.pi))


def test_discrete_mapping_inverts_the_exact_discretisation():
    A = scipy.linalg.block_diag(second_order(4.0, 0.15), [[-2.0]])
    Ts = 0.02
    F = scipy.linalg.expm(A * Ts)
    s = discrete_to_continuous(scipy.linalg.eigvals(F), Ts)
    np.testing.assert_allclose(np.sort_complex(s), np.sort_complex(scipy.linalg.eigvals(A)), atol=1e-9)
    with pytest.raises(ValueError, match="dead-beat"):
        discrete_to_continuous([0.0, 0.5], Ts)
    with pytest.raises(ValueError, match="Ts"):
        discrete_to_continuous([0.5], -1.0)


def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match="square"):
        modal_analysis(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        modal_analysis(np.array([[1.0, np.nan], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="names"):
        modal_analysis(np.eye(2), ["a"])
    with pytest.raises(ValueError, match="max_condition"):
        modal_analysis(np.eye(2), max_condition=0.5)


def test_json_and_table_round_trip():
    A = scipy.linalg.block_diag(second_order(2 * math.pi * 1.0, 0.08), [[-1.0]])
    ma = modal_analysis(A, ["p", "v", "r"])
    doc = json.loads(json.dumps(ma.to_json()))
    assert len(doc["eigenvalues"]) == 3 and all(len(e) == 2 for e in doc["eigenvalues"])
    assert doc["dominant"]["damping"] == pytest.approx(0.08)
    lam = complex(*doc["eigenvalues"][doc["dominant"]["index"]])
    assert lam == pytest.approx(complex(*doc["dominant"]["eigenvalue"]))
    text = format_table(ma)
    assert "dominant mode" in text and "0.0800" in text


def test_matrix_pencil_recovers_two_damped_modes_from_a_noisy_signal():
    from envs.modal import matrix_pencil

    t = np.arange(0.0, 10.0, 0.01)
    s1, s2 = complex(-0.5, 2 * math.pi * 0.9), complex(-2.0, 2 * math.pi * 2.5)
    y = 1.0 * np.exp(s1.real * t) * np.cos(s1.imag * t + 0.3) + 0.4 * np.exp(s2.real * t) * np.cos(s2.imag * t)
    y += 1e-4 * np.random.default_rng(0).standard_normal(t.size)
    fit = matrix_pencil(t, y, order=4)
    i = fit.strongest()
    assert fit.s[i].real == pytest.approx(s1.real, rel=1e-2)
    assert fit.s[i].imag == pytest.approx(s1.imag, rel=1e-3)
    j = fit.strongest(band_hz=(2.0, 3.0))
    assert fit.s[j] == pytest.approx(s2, rel=1e-2)
    assert fit.residual_rms < 3e-4
    with pytest.raises(ValueError, match="uniformly"):
        matrix_pencil(t[[0, 1, 3, 4, 5, 6]], y[:6], order=2)


# ----------------------------------------------------------------------------- plant ring-down
def _ring_down(case, slip, signal, perturb, eps, duration=12.0, dt=0.005):
    """Simulate the nonlinear plant after a small perturbation of one state; return t, signal."""
    from envs.integrate import integrate
    from envs.system import Plant

    plant = Plant.from_case(case, slip=slip)
    L = plant.layout
    x0 = plant.x0.copy()
    x0[L.index(perturb)] += eps
    ts, xs = integrate(lambda a, b: plant.segment_rhs(a, b), x0, 0.0, duration, dt, save_every=4)
    a, b = signal
    y = xs[:, L.index(a)] - xs[:, L.index(b)]
    return plant, ts, y


@pytest.mark.parametrize("slip", [0.1, -0.2])
def test_dominant_eigenvalue_matches_a_simulated_ring_down(slip):
    """The dominant eigenvalue of the whole-system Jacobian (rps, built-in controls)
    against the decay rate and frequency fitted to the nonlinear plant's response.

    A 1e-4 pu kick of SG1's speed; the signal is the SG speed difference (it cancels the common
    frequency mode). The matrix-pencil fit is repeated on two windows and three model orders; the
    tolerance is three times the spread of those fits plus 0.5 %, and must stay below 5 % so the
    check separates the true eigenvalue from one 20 % off.
    """
    from envs.linearize import linearize
    from envs.modal import matrix_pencil

    model = linearize("rps", slip=slip)
    dom = modal_analysis(model.A_full, model.state_names_full).dominant()
    assert dom is not None
    plant, t, y = _ring_down("rps", slip, ("SG1.omega", "SG2.omega"), "SG1.omega", 1e-4)
    fits = []
    for t_start in (1.0, 2.0):
        sel = t >= t_start
        for order in (6, 8, 10):
            fit = matrix_pencil(t[sel], y[sel], order=order)
            i = fit.strongest(band_hz=(0.1, 3.0))
            fits.append(fit.s[i])
    fits = np.array(fits)
    s_hat = np.median(fits.real) + 1j * np.median(fits.imag)
    spread_re = float(np.ptp(fits.real) / abs(s_hat.real))
    spread_im = float(np.ptp(fits.imag) / abs(s_hat.imag))
    tol_re = 3 * spread_re + 0.005
    tol_im = 3 * spread_im + 0.005
    assert tol_re < 0.05 and tol_im < 0.05, (fits, tol_re, tol_im)
    lam = dom.eigenvalue
    assert abs(s_hat.real - lam.real) / abs(lam.real) < tol_re, (s_hat, lam, tol_re)
    assert abs(s_hat.imag - lam.imag) / abs(lam.imag) < tol_im, (s_hat, lam, tol_im)
    # the same check rejects an eigenvalue 20 % off in either part
    for wrong in (complex(1.2 * lam.real, lam.imag), complex(lam.real, 0.8 * lam.imag)):
        assert (abs(s_hat.real - wrong.real) / abs(wrong.real) >= tol_re
                or abs(s_hat.imag - wrong.imag) / abs(wrong.imag) >= tol_im)


# ----------------------------------------------------------------------------- torchmpc eig
def test_cli_eig_prints_a_table_and_writes_json(tmp_path, capsys):
    from envs.linearize import linearize
    from trainers.cli import main

    out = tmp_path / "eig.json"
    assert main(["eig", "--case", "rps", "--slip", "0.1", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "dominant mode" in text and "damping" in text
    doc = json.loads(out.read_text())
    ws = doc["whole_system"]
    lam = np.array([complex(re, im) for re, im in ws["eigenvalues"]])
    ref = modal_analysis(linearize("rps", slip=0.1).A_full)
    np.testing.assert_allclose(np.sort_complex(lam), np.sort_complex(ref.eigenvalues), atol=1e-8)
    dom = ws["dominant"]
    assert complex(*dom["eigenvalue"]) == pytest.approx(lam[dom["index"]])
    assert dom["damping"] == pytest.approx(-lam[dom["index"]].real / abs(lam[dom["index"]]))
    assert 0.1 <= dom["frequency_hz"] <= 3.0
    assert len(ws["damping"]) == len(lam) == len(ws["frequency_hz"])
    assert doc["slip"] == 0.1
    assert doc["dfig_slip"]["WF"] == pytest.approx(0.1, abs=1e-4)
    assert sum(p for _, p in dom["participation"]) <= 1.0 + 1e-12


@pytest.mark.parametrize("argv, message", [
    (["eig", "--case", "no-such-case"], "no-such-case"),
    (["eig", "--case", "rps", "--slip", "nan"], "finite"),
    (["eig", "--case", "cps", "--slip", "0.1"], "DFIG"),
])
def test_cli_eig_bad_input_goes_to_stderr_with_exit_2(argv, message, capsys):
    from trainers.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "error" in err and message in err


def test_discrete_closed_loop_modal_analysis_equals_the_continuous_one():
    A = scipy.linalg.block_diag(second_order(2 * math.pi * 1.2, 0.1), second_order(3.0, 0.5), [[-4.0]])
    Ts = 0.01
    mc = modal_analysis(A, ["a", "b", "c", "d", "e"])
    md = modal_analysis(scipy.linalg.expm(A * Ts), ["a", "b", "c", "d", "e"], sample_time=Ts)
    np.testing.assert_allclose(md.eigenvalues, mc.eigenvalues, atol=1e-9)
    np.testing.assert_allclose(md.damping, mc.damping, atol=1e-10)
    np.testing.assert_allclose(md.participation_abs, mc.participation_abs, atol=1e-9)
    assert md.dominant().damping == pytest.approx(0.1)


def test_participation_equals_the_inverse_eigenvector_computation_on_a_simple_system():
    """Left eigenvectors normalised per mode give the same participations as ``V^-1`` (independent
    computation) on a non-defective matrix, and no mode is grouped."""
    A = random_matrix(6, 7)
    ma = modal_analysis(A)
    assert ma.groups == ()
    W = np.linalg.inv(ma.right)
    np.testing.assert_allclose(ma.participation, ma.right * W.T, atol=1e-12)


def test_defective_eigenvalue_gets_the_participation_of_its_spectral_projector():
    """A = S J S^-1 with J = [[0, 1], [0, 0]] (+) [-1] (+) [-3]: the double eigenvalue 0 is defective
    (the eigenvector matrix is singular). Its two modes form a group whose participations are
    diag(Pi) / 2, Pi = S diag(1, 1, 0, 0) S^-1 the spectral projector (computed here from S);
    the simple modes keep their own (sensitivity) participations; every column sums to 1."""
    rng = np.random.default_rng(3)
    J = scipy.linalg.block_diag([[0.0, 1.0], [0.0, 0.0]], [[-1.0]], [[-3.0]])
    S = rng.standard_normal((4, 4)) + 3 * np.eye(4)
    Si = np.linalg.inv(S)
    A = S @ J @ Si
    ma = modal_analysis(A, ["a", "b", "c", "d"])
    assert len(ma.groups) == 1 and len(ma.groups[0]) == 2
    g = list(ma.groups[0])
    assert np.all(np.abs(ma.eigenvalues[g]) < 1e-6)
    Pi = S @ np.diag([1.0, 1.0, 0.0, 0.0]) @ Si
    for i in g:
        np.testing.assert_allclose(ma.participation[:, i], np.diagonal(Pi) / 2, atol=1e-8)
    for lam_true, col in ((-1.0, 2), (-3.0, 3)):
        i = int(np.argmin(np.abs(ma.eigenvalues - lam_true)))
        np.testing.assert_allclose(ma.participation[:, i], S[:, col] * Si[col, :], atol=1e-10)
    np.testing.assert_allclose(ma.participation.sum(axis=0), np.ones(4), atol=1e-10)
    np.testing.assert_allclose(ma.participation_abs.sum(axis=0), np.ones(4), atol=1e-12)
    # the rounding split of the Jordan pair (about 1e-8) is neither "unstable" nor "oscillatory"
    assert ma.unstable().size == 0 and ma.oscillatory().size == 0
    np.testing.assert_allclose(ma.representative()[g], 0.0, atol=1e-12)


def _classical_case(tmp_path):
    """cps with every synchronous machine classical: the one-axis model with constant E'
    (T'd0 = 1e9 s, no exciter: the field voltage is held) and no saliency (Xq = X'd)."""
    from pathlib import Path

    doc = json.loads((Path(__file__).resolve().parents[1] / "envs" / "cases" / "cps.json").read_text())
    for g in doc["generators"]:
        g["control"] = "external"
        g["params"] = {"model": "one-axis", "td0p": 1e9, "xq": 0.3}
    path = tmp_path / "cps-classical.json"
    path.write_text(json.dumps(doc))
    return path


def test_all_classical_case_participation_factors(tmp_path):
    """The machine-only model of an all-classical case has a defective zero eigenvalue (angle
    reference and common speed of undamped machines, D = 0, inputs held) next to three E' modes at
    -1e-9: its participation factors are grouped, sum to 1 for every mode, and ``torchmpc eig``
    succeeds on the case."""
    from envs.linearize import linearize
    from trainers.cli import main

    path = _classical_case(tmp_path)
    model = linearize(str(path))
    for A, names in ((model.A_sys, model.state_names_machine), (model.A_full, model.state_names_full)):
        ma = modal_analysis(A, names)
        np.testing.assert_allclose(ma.participation.sum(axis=0), np.ones(ma.n), atol=1e-9)
        np.testing.assert_allclose(ma.participation_abs.sum(axis=0), np.ones(ma.n), atol=1e-12)
        assert np.all(np.isfinite(ma.participation))
    ma = modal_analysis(model.A_sys, model.state_names_machine)
    assert ma.groups and all(np.all(np.abs(ma.eigenvalues[list(g)]) < 1e-5) for g in ma.groups)
    # the zero cluster is not listed as an "oscillation" (its split is about 1e-7 rad/s)
    assert all(m.frequency_hz > 0.1 for m in ma.least_damped(count=ma.n))
    assert ma.unstable().size == 0
    out = tmp_path / "eig.json"
    assert main(["eig", "--case", str(path), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["machine_only"]["n_states"] == ma.n
