"""Model bank (Eq. 24-27, Appendix B): discretisation, augmentation and prediction matrices."""
import warnings

import numpy as np
import pytest
import torch
from scipy.signal import cont2discrete

from torchmpc.bank import DEFAULT_SLIPS, DisturbanceModel, ModelBank, ModelBankWarning
from torchmpc.errors import ModelBankError, NonFiniteError, ShapeError, UnknownOptionError
from torchmpc.interaction import InteractionModel


def random_model(rng, nx=3, nu=2, ny=2, ni=2, nw=1, stable=True):
    A1 = rng.normal(size=(nx, nx))
    A2 = rng.normal(size=(nx, ni))
    M_ii = 0.3 * rng.normal(size=(ni, nx))
    if stable:  # shift so that A = A1 + A2 M_ii is Hurwitz
        A = A1 + A2 @ M_ii
        A1 = A1 - (np.max(np.linalg.eigvals(A).real) + 1.0) * np.eye(nx)
    return InteractionModel.from_blocks(
        A1, A2, rng.normal(size=(nx, nu)), rng.normal(size=(ny, nx)), rng.normal(size=(ny, ni)), M_ii,
        x_op=rng.normal(size=nx), u_op=rng.normal(size=nu), y_op=rng.normal(size=ny),
        i_op=rng.normal(size=ni), Bd=rng.normal(size=(nx, nw)))


@pytest.fixture(scope="module")
def models():
    rng = np.random.default_rng(1)
    return [random_model(rng) for _ in range(5)]


@pytest.fixture(scope="module")
def bank(models):
    return ModelBank.from_continuous(models, dt=0.02, Np=8, Nu=3)


def test_contract_shapes(bank):
    n, nxa, nx, nu, ny, ni, Np, Nu = 5, 4, 3, 2, 2, 2, 8, 3
    expected = dict(F=(n, nxa, nxa), G=(n, nxa, nu), E=(n, nxa, nx), f=(n, nxa), H=(n, ny, nxa),
                    g=(n, ny), Bd=(n, nx, 1), slips=(n,), x_op=(n, nx), u_op=(n, nu), y_op=(n, ny),
                    i_op=(n, ni), A2=(n, nx, ni), C2=(n, ny, ni), M_ii=(n, ni, nx),
                    Phi=(n, Np * ny, nxa), Gam=(n, Np * ny, Np * nu), Theta=(n, Np * ny, Nu * nu),
                    Lam=(n, Np * ny, nu), Psi=(n, Np * ny, nxa), c=(n, Np * ny), Se=(Np * nu, Nu * nu))
    for k, s in expected.items():
        t = getattr(bank, k)
        assert tuple(t.shape) == s, k
        assert t.dtype == torch.float64, k
    assert torch.equal(bank.slips, torch.tensor(DEFAULT_SLIPS, dtype=torch.float64))
    assert (bank.n, bank.nxa, bank.nx, bank.nd, bank.nu, bank.ny, bank.ni) == (5, 4, 3, 1, 2, 2, 2)


def test_discretisation_equals_scipy_zoh_with_affine_column(models, bank):
    """F, [G E f] equal cont2discrete(zoh) of the augmented system with the affine term as an input."""
    for j, m in enumerate(models):
        A = m.A.numpy()
        B = m.B.numpy()
        Bd = m.Bd.numpy()
        a = -(A @ m.x_op.numpy() + B @ m.u_op.numpy())
        Aa = np.block([[A, Bd], [np.zeros((1, 4))]])
        Ba = np.block([[B, np.eye(3), a[:, None]], [np.zeros((1, 6))]])
        Ca = np.hstack([m.C.numpy(), np.zeros((2, 1))])
        Fd, Gd, Hd, _, _ = cont2discrete((Aa, Ba, Ca, np.zeros((2, 6))), 0.02, method="zoh")
        np.testing.assert_allclose(bank.F[j].numpy(), Fd, rtol=0, atol=1e-13)
        np.testing.assert_allclose(bank.G[j].numpy(), Gd[:, :2], rtol=0, atol=1e-13)
        np.testing.assert_allclose(bank.E[j].numpy(), Gd[:, 2:5], rtol=0, atol=1e-13)
        np.testing.assert_allclose(bank.f[j].numpy(), Gd[:, 5], rtol=0, atol=1e-13)
        np.testing.assert_allclose(bank.H[j].numpy(), Hd, rtol=0, atol=0)
        np.testing.assert_allclose(bank.g[j].numpy(), m.y_op.numpy() - m.C.numpy() @ m.x_op.numpy(), atol=1e-15)
    # disturbance rows: integrating (identity), no input, no h_x, no affine term
    assert torch.equal(bank.F[:, 3:, 3:], torch.ones(5, 1, 1, dtype=torch.float64))
    assert torch.count_nonzero(bank.F[:, 3:, :3]) == 0
    assert torch.count_nonzero(bank.E[:, 3:]) == 0 and torch.count_nonzero(bank.G[:, 3:]) == 0
    assert torch.count_nonzero(bank.f[:, 3:]) == 0


def test_operating_point_is_an_equilibrium(bank):
    """At (x_op, u_op, h = 0, d = 0) the discrete affine model stays put and outputs y_op."""
    x = bank.initial_state(1)
    u = bank.u_op  # (n, nu): each member at its own input
    for j in range(bank.n):
        xn = bank.F[j] @ x[0, j] + bank.G[j] @ u[j] + bank.f[j]
        torch.testing.assert_close(xn, x[0, j], rtol=0, atol=1e-12)
        torch.testing.assert_close(bank.H[j] @ x[0, j] + bank.g[j], bank.y_op[j], rtol=0, atol=1e-12)


def _rng_inputs(bank, batch, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, bank.n, bank.nxa, generator=g, dtype=torch.float64)
    u_prev = torch.randn(batch, bank.nu, generator=g, dtype=torch.float64)
    dU = torch.randn(batch, bank.Nu * bank.nu, generator=g, dtype=torch.float64)
    h_x = torch.randn(batch, bank.n, bank.nx, generator=g, dtype=torch.float64)
    h_y = torch.randn(batch, bank.n, bank.ny, generator=g, dtype=torch.float64)
    return x, u_prev, dU, h_x, h_y


@pytest.mark.parametrize("disturbance", [DisturbanceModel(), DisturbanceModel(torque=True, output=(1,)),
                                         DisturbanceModel(torque=False, output=(0, 1))])
def test_stacked_prediction_equals_step_by_step_rollout(models, disturbance):
    bank = ModelBank.from_continuous(models, dt=0.05, Np=7, Nu=3, disturbance=disturbance)
    x, u_prev, dU, h_x, h_y = _rng_inputs(bank, 4, 0)
    # independent construction of the input sequence: u_{k+q} = u_prev + sum_{r <= min(q, Nu-1)} dU_r
    moves = dU.reshape(4, bank.Nu, bank.nu)
    U = torch.stack([u_prev + moves[:, :min(q, bank.Nu - 1) + 1].sum(1) for q in range(bank.Np)], dim=1)
    Y_roll = bank.rollout(x, U, h_x, h_y)  # (batch, n, Np, ny), written step by step
    Y = bank.predict_stack(x, u_prev, dU, h_x, h_y)
    torch.testing.assert_close(Y, Y_roll.reshape(4, bank.n, -1), rtol=0, atol=1e-12)
    # the raw Gam path with the explicit input sequence, and a hand loop of F powers
    Y_gam = (torch.einsum("nra,Bna->Bnr", bank.Phi, x) + torch.einsum("nrm,Bm->Bnr", bank.Gam, U.reshape(4, -1))
             + torch.einsum("nra,Bna->Bnr", bank.Psi, torch.einsum("nax,Bnx->Bna", bank.E, h_x) + bank.f)
             + bank.g.repeat(1, bank.Np) + h_y.repeat(1, 1, bank.Np))
    torch.testing.assert_close(Y_gam, Y, rtol=0, atol=1e-12)


def test_prediction_blocks_by_matrix_powers(bank):
    """Phi, Gam, Psi blocks equal H F^p, H F^(p-1-q) G, H sum F^q (numpy matrix_power)."""
    ny, nu = bank.ny, bank.nu
    for j in range(bank.n):
        F, G, H = bank.F[j].numpy(), bank.G[j].numpy(), bank.H[j].numpy()
        for p in range(1, bank.Np + 1):
            r = slice((p - 1) * ny, p * ny)
            np.testing.assert_allclose(bank.Phi[j, r].numpy(), H @ np.linalg.matrix_power(F, p), atol=1e-12)
            S = sum(np.linalg.matrix_power(F, q) for q in range(p))
            np.testing.assert_allclose(bank.Psi[j, r].numpy(), H @ S, atol=1e-12)
            for q in range(bank.Np):
                blk = bank.Gam[j, r, q * nu:(q + 1) * nu].numpy()
                ref = H @ np.linalg.matrix_power(F, p - 1 - q) @ G if q <= p - 1 else np.zeros((ny, nu))
                np.testing.assert_allclose(blk, ref, atol=1e-12)


def test_theta_lam_consistent_with_gam_and_se(bank):
    """Theta = sum of Gam's column blocks q >= r (r < Nu-1) / q >= Nu-1; Lam = sum of all of them."""
    nu, Np, Nu = bank.nu, bank.Np, bank.Nu
    Gb = bank.Gam.reshape(bank.n, -1, Np, nu)
    torch.testing.assert_close(bank.Lam, Gb.sum(2), rtol=0, atol=1e-13)
    for r in range(Nu):
        ref = Gb[:, :, r:, :].sum(2)  # move r changes every input from step r on (incl. the held tail)
        torch.testing.assert_close(bank.Theta[..., r * nu:(r + 1) * nu], ref, rtol=0, atol=1e-13)
    # c = Psi f + 1 kron g
    ref_c = torch.einsum("nra,na->nr", bank.Psi, bank.f) + bank.g.repeat(1, Np)
    torch.testing.assert_close(bank.c, ref_c, rtol=0, atol=1e-13)


def test_coupling_uses_each_members_operating_point(models, bank):
    g = torch.Generator().manual_seed(3)
    i_meas = torch.randn(2, 2, generator=g, dtype=torch.float64)
    x = torch.randn(2, 5, 4, generator=g, dtype=torch.float64)
    h_x, h_y = bank.coupling(i_meas, x)
    for j, m in enumerate(models):
        dI = i_meas - m.i_op
        dx = x[:, j, :3] - m.x_op
        r = dI - dx @ m.M_ii.T
        torch.testing.assert_close(h_x[:, j], r @ m.A2.T, rtol=0, atol=1e-14)
        torch.testing.assert_close(h_y[:, j], r @ m.C2.T, rtol=0, atol=1e-14)


def test_float32_copy_predicts_close_to_float64(bank):
    b32 = bank.to(torch.float32)
    assert all(getattr(b32, k).dtype == torch.float32 for k in ("F", "Phi", "Theta", "c", "x_op"))
    x, u_prev, dU, h_x, h_y = _rng_inputs(bank, 3, 1)
    Y64 = bank.predict_stack(x, u_prev, dU, h_x, h_y)
    Y32 = b32.predict_stack(x.float(), u_prev.float(), dU.float(), h_x.float(), h_y.float())
    torch.testing.assert_close(Y32.double(), Y64, rtol=1e-5, atol=1e-5)


def test_unstable_member_warns_or_raises():
    rng = np.random.default_rng(5)
    ms = [random_model(rng, stable=False) for _ in range(3)]
    # make one clearly unstable
    bad = ms[1]
    ms[1] = InteractionModel.from_blocks(bad.A1.numpy() + 5 * np.eye(3), bad.A2, bad.B, bad.C1, bad.C2,
                                         bad.M_ii, Bd=bad.Bd)
    with pytest.warns(ModelBankWarning, match="unstable"):
        ModelBank.from_continuous(ms, 0.01, 5, 2, slips=[0.1, 0.0, -0.1])
    with pytest.raises(ModelBankError, match="spectral radius"):
        ModelBank.from_continuous(ms, 0.01, 5, 2, slips=[0.1, 0.0, -0.1], unstable="error")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ModelBank.from_continuous(ms, 0.01, 5, 2, slips=[0.1, 0.0, -0.1], unstable="ignore")


def test_stable_bank_does_not_warn(models):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ModelBank.from_continuous(models, 0.02, 5, 2)


def test_bad_inputs_raise_typed_errors(models, bank):
    with pytest.raises(ModelBankError, match="max_exponent_norm"):
        ModelBank.from_continuous(models, dt=1e4, Np=5, Nu=2)
    with pytest.raises(ModelBankError, match="not detectable"):
        ModelBank.from_continuous(models, 0.02, 5, 2, disturbance=DisturbanceModel(output=(0, 1)))
    with pytest.raises(ModelBankError, match="horizons"):
        ModelBank.from_continuous(models, 0.02, 3, 4)
    with pytest.raises(ModelBankError, match="dt"):
        ModelBank.from_continuous(models, -0.1, 3, 2)
    with pytest.raises(UnknownOptionError):
        ModelBank.from_continuous(models, 0.02, 3, 2, unstable="maybe")
    with pytest.raises(ShapeError, match="slips"):
        ModelBank.from_continuous(models[:3], 0.02, 3, 2)
    with pytest.raises(ShapeError, match="output indices"):
        ModelBank.from_continuous(models, 0.02, 3, 2, disturbance=DisturbanceModel(output=(2,)))
    rng = np.random.default_rng(9)
    with pytest.raises(ShapeError, match="expected sizes"):
        ModelBank.from_continuous([models[0], random_model(rng, nu=1)], 0.02, 3, 2, slips=[0, 1])
    nobd = InteractionModel.from_blocks(models[0].A1, models[0].A2, models[0].B, models[0].C1,
                                        models[0].C2, models[0].M_ii)
    with pytest.raises(ModelBankError, match="Bd"):
        ModelBank.from_continuous([nobd], 0.02, 3, 2, slips=[0.0])
    ModelBank.from_continuous([nobd], 0.02, 3, 2, slips=[0.0], disturbance=DisturbanceModel(torque=False, output=(0,)))
    x, u_prev, dU, h_x, h_y = _rng_inputs(bank, 2, 0)
    with pytest.raises(ShapeError, match=r"expected shape \(batch, 6\)"):
        bank.predict_stack(x, u_prev, dU[:, :4], h_x, h_y)
    with pytest.raises(ShapeError, match="x: expected"):
        bank.predict_stack(x[:, :3], u_prev, dU, h_x, h_y)
    with pytest.raises(NonFiniteError):
        InteractionModel.from_blocks(np.full((3, 3), np.nan), *[np.zeros(s) for s in ((3, 2), (3, 2), (2, 3), (2, 2), (2, 3))])


def test_sg_sized_bank_single_input():
    """The same code serves synchronous machines: nx 3, nu 1, ny 2, ni 2."""
    rng = np.random.default_rng(8)
    ms = [random_model(rng, nu=1) for _ in range(2)]
    bank = ModelBank.from_continuous(ms, 0.02, 5, 5, slips=[0.0, 1.0])
    x, u_prev, dU, h_x, h_y = _rng_inputs(bank, 2, 4)
    U = u_prev[:, None, :] + torch.cumsum(dU.reshape(2, 5, 1), dim=1)  # Nu = Np: every step moves
    torch.testing.assert_close(bank.predict_stack(x, u_prev, dU, h_x, h_y),
                               bank.rollout(x, U, h_x, h_y).reshape(2, 2, -1), rtol=0, atol=1e-12)


def test_gains_one_step_and_dc(models, bank):
    torch.testing.assert_close(bank.gain("one_step"), bank.Gam[:, :bank.ny, :bank.nu], rtol=0, atol=1e-14)
    dc = bank.gain("dc")
    for j, m in enumerate(models):  # continuous steady state: 0 = A x + B u  ->  y = -C A^-1 B u
        ref = -m.C.numpy() @ np.linalg.solve(m.A.numpy(), m.B.numpy())
        np.testing.assert_allclose(dc[j].numpy(), ref, rtol=1e-9, atol=1e-12)
    with pytest.raises(UnknownOptionError):
        bank.gain("static")


def test_agrees_with_the_mpc_sides_independent_prediction_matrices(bank):
    """Contract check with helper MPC's explicit-summation construction (torchmpc.testing)."""
    from torchmpc.testing import prediction_matrices

    for j in range(bank.n):
        ref = prediction_matrices(*(getattr(bank, k)[j].numpy() for k in ("F", "G", "E", "f", "H", "g")),
                                  bank.Np, bank.Nu)
        for name, r in zip(("Phi", "Theta", "Lam", "Psi", "c"), ref):
            np.testing.assert_allclose(getattr(bank, name)[j].numpy(), r, rtol=0, atol=1e-12, err_msg=name)
