"""Issue 10's ride-through criterion in the studies' own closed loop (``run_controlled``, FRT in
force for every controller): a bolted three-phase fault at B3-1 and at the farm's grid terminal
B4 (T1's HV side; the LV terminal cannot be bolted in the reduced network), cleared after 0.1 s,
at the fault study's 1 ms control sample and the default (matched) MPC tuning."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

#: the protection band of ``tests/test_frt.py``: below the crowbar's DC trigger, above 0.8 pu
VDC_LOW = 0.8


def _run(kind, bus):
    import warnings

    from envs.faults import BusFault
    from trainers.studies.fault import run_controlled

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_controlled("rps", kind, [BusFault(bus, 0.0, t_on=0.05, t_clear=0.15)], 1.0, control_dt=0.001)


_RUNS: dict = {}


def _cached(kind, bus):
    if (kind, bus) not in _RUNS:
        _RUNS[(kind, bus)] = _run(kind, bus)
    return _RUNS[(kind, bus)]


def _vdc_pu(tr):
    from envs.frt import FRTParams

    return tr.measurements["WF"]["Vdc"] / FRTParams().vdc_nom


@pytest.mark.slow
@pytest.mark.parametrize("bus", ["B4", "B3-1"])
@pytest.mark.parametrize("kind", ["pi", "bdm", "adm"])
def test_bolted_fault_is_ridden_through_and_every_qp_converges(kind, bus):
    """The run completes (no DC-link collapse, no stop), the FRT was in force and acted (the
    crowbar fired), Vdc stays below the crowbar's DC trigger, and for the MPCs the box QP found a
    KKT point in every sample (no safe fallback, no adapter error)."""
    from envs.frt import FRTParams

    tr = _cached(kind, bus)
    assert tr.completed and tr.meta["stop_reason"] is None and tr.meta["frt"] is True
    assert tr.measurements["WF"]["crowbar"].max() == 1.0
    assert _vdc_pu(tr).max() < FRTParams().vdc_crowbar_on
    if kind != "pi":
        assert tr.meta["qp_fallbacks"] == 0 and tr.meta["controller_error"] is None
        assert tr.meta["move_weight"]["rule"] == "matched"


#: measured below the band (min Vdc, pu): after the crowbar releases inside the fault (terminal
#: voltage < 0.1 pu) the MPC keeps driving the rotor and draws 0.05-0.09 pu of rotor power from the
#: DC link (ADM-MPC at B4), which the GSC cannot replace from the collapsed grid voltage. The MPC's
#: soft rotor-current constraint does not fix it: ADM-MPC at B4 with rotor_current_limit_pu = 1.5
#: or 1.0 loses the DC link (Vdc 0.099 pu, the model-validity stop; trainers/tuning.md)
_BELOW = {("bdm", "B3-1"): 0.794, ("adm", "B4"): 0.732, ("adm", "B3-1"): 0.775}


def _band_case(kind, bus):
    if (kind, bus) not in _BELOW:
        return pytest.param(kind, bus)
    return pytest.param(kind, bus, marks=pytest.mark.xfail(strict=True, reason=(
        f"Vdc dips to {_BELOW[(kind, bus)]} pu (measured): the MPC drives the rotor from the DC link "
        f"after the crowbar releases inside the fault (open)")))


@pytest.mark.slow
@pytest.mark.parametrize("kind,bus", [_band_case(k, b) for k in ("pi", "bdm", "adm") for b in ("B4", "B3-1")])
def test_bolted_fault_keeps_vdc_above_the_protection_band(kind, bus):
    """Vdc stays above 0.8 pu (the lower edge of the band of ``tests/test_frt.py``)."""
    assert _vdc_pu(_cached(kind, bus)).min() > VDC_LOW
