"""Acceptance of filters and banks with a stated stability margin (torchmpc/stability.py)."""
import numpy as np
import pytest

from torchmpc.bank import ModelBank, ModelBankWarning
from torchmpc.errors import ModelBankError
from torchmpc.estimation import KalmanBank, NoiseModel, steady_state_gains
from torchmpc.interaction import InteractionModel
from torchmpc.stability import DEFAULT_STABILITY_MARGIN, require_schur_stable, undetectable_modes

DT = 0.05


def _member(a_slow: float, observed: bool) -> InteractionModel:
    """Two states, ``A = diag(-a_slow, -2)`` (continuous), one output, one current.

    The measured-current pair the filter is designed on sees ``C1 = [1, 1]`` (``observed``) or
    ``C1 = [0, 1]`` (the slow mode unobservable); the interaction pair ``C1 + C2 M_ii`` always sees
    both states, so the bank itself is detectable."""
    A1 = np.diag([-a_slow, -2.0])
    C1 = np.array([[1.0, 1.0]]) if observed else np.array([[0.0, 1.0]])
    return InteractionModel.from_blocks(A1, np.zeros((2, 1)), np.array([[1.0], [1.0]]), C1,
                                        np.array([[1.0]]), np.array([[1.0, 0.0]]), Bd=np.zeros((2, 0)))


def _bank(bad: int, a_slow: float) -> ModelBank:
    from torchmpc.bank import DisturbanceModel

    models = [_member(0.5, True), _member(0.5, True), _member(0.5, True)]
    models[bad] = _member(a_slow, False)
    return ModelBank.from_continuous(models, DT, 4, 2, slips=(0.2, 0.1, -0.1),
                                     disturbance=DisturbanceModel(torque=False))


def test_marginal_filter_is_rejected_naming_model_and_mode():
    """Member 1's filter has an unobservable mode at exp(-a dt) = 1 - 1e-14: its error dynamics
    can never be faster than that. The error names the member (index, slip), the eigenvalue and
    by how much it misses the margin."""
    a = 1e-14 / DT
    bank = _bank(1, a)
    lam = float(np.exp(-a * DT))
    assert 1.0 - lam == pytest.approx(1e-14, rel=1e-3)
    with pytest.raises(ModelBankError) as exc:
        KalmanBank(bank)
    msg = str(exc.value)
    assert msg.startswith("model 1 (slip 0.1")
    assert f"|lambda| = {lam:.16g}" in msg
    assert f"{lam - (1 - DEFAULT_STABILITY_MARGIN):.3g} above" in msg


def test_slow_filter_is_accepted_exactly_inside_its_margin():
    """A comfortably stable filter passes; the margin is the bound on the spectral radius of the
    error dynamics (I - L H) F: accepted just below 1 - rho, rejected just above, on the member
    that has the slow unobservable mode (rho = exp(-a dt) exactly)."""
    a = 1e-3 / DT   # unobservable mode at exp(-1e-3) = 1 - 9.995e-4
    bank = _bank(2, a)
    kb = KalmanBank(bank)
    rho = np.exp(-a * DT)
    for j in range(3):
        F, H, L = (kb.F_est[j].numpy(), kb.H_est[j].numpy(), kb.L[j].numpy())
        r = require_schur_stable((np.eye(F.shape[0]) - L @ H) @ F)
        assert r <= 1 - DEFAULT_STABILITY_MARGIN
    assert r == pytest.approx(rho, abs=1e-12)
    KalmanBank(bank, stability_margin=0.999 * (1 - rho))
    with pytest.raises(ModelBankError, match=r"model 2 \(slip -0.1"):
        KalmanBank(bank, stability_margin=1.001 * (1 - rho))
    with pytest.raises(ModelBankError, match="margin"):
        KalmanBank(bank, stability_margin=0.0)


def test_closed_loop_check_reports_each_mode():
    A = np.diag([1.0 - 1e-14, 0.5, -1.2])
    with pytest.raises(ModelBankError) as exc:
        require_schur_stable(A, 1e-6, "test loop")
    msg = str(exc.value)
    assert msg.startswith("test loop is not stable with margin 1e-06")
    assert "|lambda| = 1.2," in msg and "|lambda| = 0.99999999999999" in msg
    assert msg.index("|lambda| = 1.2,") < msg.index("|lambda| = 0.9999")   # worst first
    assert require_schur_stable(np.diag([0.5, -0.9]), 1e-6) == pytest.approx(0.9)


def test_dare_user_checks_detectability_before_solving():
    """An unobservable mode at 1 - 1e-14 is named from the pair itself, whatever the Riccati
    solver would make of the ill-posed equation."""
    F = np.diag([1.0 - 1e-14, 0.5])
    H = np.array([[0.0, 1.0]])
    Q, R = np.eye(2) * 1e-8, np.eye(1) * 1e-6
    assert undetectable_modes(F, H) == [pytest.approx(1.0 - 1e-14, abs=1e-16)]
    with pytest.raises(ModelBankError, match="unobservable mode"):
        steady_state_gains(F, H, Q, R)


def test_bank_detectability_uses_the_margin():
    """The bank's PBH test covers every mode with |lambda| > 1 - margin: a mode at 1 - 1e-7 that
    no output sees is rejected by ModelBank itself, naming the member and the mode."""
    from torchmpc.bank import DisturbanceModel

    a = 1e-7 / DT
    m = InteractionModel.from_blocks(np.diag([-a, -2.0]), np.zeros((2, 1)), np.array([[1.0], [1.0]]),
                                     np.array([[0.0, 1.0]]), np.array([[0.0]]), np.array([[1.0, 0.0]]),
                                     Bd=np.zeros((2, 0)))
    with pytest.raises(ModelBankError, match=r"model 0 \(slip 0.5\).*not detectable.*0\.9999999"):
        ModelBank.from_continuous([m], DT, 4, 2, slips=(0.5,), disturbance=DisturbanceModel(torque=False))


def test_marginal_member_is_not_reported_unstable_by_rounding():
    """A member with an exact double integrator (a Jordan block at s = 0, written in a rotated
    basis) has discrete eigenvalues 1 only up to rounding (about 1 +- 1e-8): it is marginal, not
    unstable, and unstable="error" accepts it."""
    from torchmpc.bank import DisturbanceModel

    rng = np.random.default_rng(4)
    S = rng.standard_normal((3, 3)) + 2 * np.eye(3)
    A = S @ np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, -2.0]]) @ np.linalg.inv(S)
    C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) @ np.linalg.inv(S)
    m = InteractionModel.from_blocks(A, np.zeros((3, 1)), S @ np.array([[0.0], [1.0], [1.0]]), C,
                                     np.zeros((2, 1)), np.zeros((1, 3)), Bd=np.zeros((3, 0)))
    bank = ModelBank.from_continuous([m], DT, 4, 2, slips=(0.5,), disturbance=DisturbanceModel(torque=False),
                                     unstable="error")
    rho = np.max(np.abs(np.linalg.eigvals(bank.F[0].numpy())))
    assert abs(rho - 1.0) < DEFAULT_STABILITY_MARGIN
