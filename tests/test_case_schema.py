"""The strict case schema: unknown keys, the parameter blocks the plant reads, frequency and base,
pickling, and the slip fixed point's tolerance."""
import pickle

import numpy as np
import pytest

from envs.case import GENERATOR_BLOCKS, case_from_dict, load_case
from envs.errors import CaseError
from envs.system import Plant


@pytest.fixture(scope="module")
def rps_dict():
    return load_case("rps").to_dict()


@pytest.fixture(scope="module")
def rps_plant():
    return Plant.from_case("rps")


def _edit(d, edit):
    d = pickle.loads(pickle.dumps(d))  # a deep copy
    edit(d)
    return d


@pytest.mark.parametrize("edit, where, near", [
    (lambda d: d["generators"][2].setdefault("params", {}).update(xmm_typo=3.0),
     "generators[2].params.xmm_typo", "'xm'"),
    (lambda d: d["generators"][0].update(exciter={"kaa": 50.0}), "generators[0].exciter.kaa", "'ka'"),
    (lambda d: d["generators"][0].update(governer={}), "generators[0].governer", "'governor'"),
    (lambda d: d["generators"][2].update(converter={"dc_omega": 20.0}), "generators[2].converter.dc_omega",
     "'dc_omega_n'"),
    (lambda d: d["generators"][2]["dispatch"].update(p_puu=0.5), "generators[2].dispatch.p_puu", "'p_pu'"),
    (lambda d: d.update(generatorz=[]), "case.generatorz", "'generators'"),
    (lambda d: d["buses"][0].update(kvv=20.0), "buses[0].kvv", "'kv'"),
])
def test_an_unknown_key_is_rejected_with_its_place_and_the_nearest_name(rps_dict, edit, where, near):
    with pytest.raises(CaseError) as exc:
        case_from_dict(_edit(rps_dict, edit))
    msg = str(exc.value)
    assert msg.startswith(f"{where}: unknown") and f"did you mean {near}?" in msg


@pytest.mark.parametrize("edit, msg", [
    # a control parameter in the machine block names the block it belongs to
    (lambda d: d["generators"][0].update(params={"ka": 50.0}), "'ka' is a field of the 'exciter' block"),
    # fields the case sets elsewhere, or that no equation uses
    (lambda d: d["generators"][0].update(params={"s_mva": 100.0}), "generators[0].params.s_mva: not a case parameter"),
    (lambda d: d["generators"][2].update(converter={"x_choke": 0.2}), "x_choke: not a case parameter"),
    (lambda d: d["generators"][2].update(rsc={"mode": 1.0}), "set by dispatch.q_mode"),
    # a block for a part the control does not build would be ignored
    (lambda d: d["generators"][0].update(control="avr", pss={"kstab": 5.0}), "only for control 'avr-pss'"),
    (lambda d: d["generators"][2].update(control="external", rsc={"alpha_o": 5.0}), "only for control 'pi'"),
    (lambda d: d["generators"][2].update(rsc={"x_droop": 0.05}), "rsc.x_droop: a parameter of the voltage loop"),
    # values: numbers, the component's own ranges; only the governor can be switched off
    (lambda d: d["generators"][0].update(exciter={"ka": "big"}), "generators[0].exciter.ka: expected a number"),
    (lambda d: d["generators"][0].update(exciter={"ka": -1.0}), "ExciterParams.ka"),
    (lambda d: d["generators"][0].update(exciter=None), "only governor can be switched off"),
    (lambda d: d["generators"][2].update(converter={"feedforward": 1}), "expected true or false"),
])
def test_every_block_parameter_is_used_or_rejected(rps_dict, edit, msg):
    with pytest.raises(CaseError, match=None) as exc:
        case_from_dict(_edit(rps_dict, edit))
    assert msg in str(exc.value)


@pytest.mark.parametrize("gen, block, values, read", [
    ("SG1", "exciter", {"ka": 50.0}, lambda p: p.sg_units[0].ep.ka),
    ("SG1", "pss", {"kstab": 5.0}, lambda p: p.sg_units[0].sp.kstab),
    ("SG1", "governor", {"r": 0.1}, lambda p: p.sg_units[0].gp.r),
    ("SG1", "params", {"H": 4.0}, lambda p: p.sg_units[0].p.h),
    ("WF", "rsc", {"alpha_o": 5.0}, lambda p: p.dfig_units[0].rp.alpha_o),
    ("WF", "converter", {"dc_omega_n": 20.0}, lambda p: p.dfig_units[0].cp.dc_omega_n),
    ("WF", "params", {"xm": 3.2}, lambda p: p.dfig_units[0].p.xm),
])
def test_each_parameter_block_is_read_by_the_plant(rps_plant, gen, block, values, read):
    case = load_case("rps").replace_generator(gen, **{block: values})
    plant = Plant.from_case(case)
    assert read(plant) == next(iter(values.values()))
    assert read(rps_plant) != read(plant)
    # the changed parameter changes the dynamics: the Jacobian at the operating point
    J0, J1 = rps_plant.jacobian(), plant.jacobian()
    assert J0.shape == J1.shape and np.max(np.abs(J1 - J0)) > 1e-3


def test_the_exciter_gain_moves_the_electromechanical_eigenvalues(rps_plant):
    plant = Plant.from_case(load_case("rps").replace_generator("SG1", exciter={"ka": 50.0}))
    lam0 = np.sort_complex(rps_plant.eigenvalues())
    lam1 = np.sort_complex(plant.eigenvalues())
    assert np.max(np.abs(lam1 - lam0)) > 0.1


def test_governor_null_builds_no_governor_and_holds_the_mechanical_power(rps_plant):
    case = load_case("rps").replace_generator("SG2", governor=None)
    assert case.generator("SG2").overrides("governor") is None
    plant = Plant.from_case(case)
    fast_off = Plant.from_case(case, fast=False)
    assert "SG2/gov" not in plant.layout.blocks and "SG1/gov" in plant.layout.blocks
    assert plant.layout.size == rps_plant.layout.size - 2
    assert np.max(np.abs(plant.rhs(0.0, plant.x0))) < 1e-8  # still at rest
    rng = np.random.default_rng(3)
    for _ in range(3):  # the fused kernel and the component modules agree without the governor
        x = plant.x0 + rng.normal(size=plant.x0.size) * 0.02
        np.testing.assert_allclose(plant.rhs(0.0, x), fast_off.rhs(0.0, x), rtol=1e-11, atol=1e-11)
    # without its governor SG2 runs on the operating point's mechanical power: every derivative
    # equals that of the governed plant with its governor states held at the operating point
    gov = rps_plant.layout.block("SG2/gov")
    x = plant.x0 + rng.normal(size=plant.x0.size) * 0.02
    x_gov = np.concatenate([x[:gov.start], rps_plant.x0[gov], x[gov.start:]])
    dx, dx_gov = plant.rhs(0.0, x), rps_plant.rhs(0.0, x_gov)
    np.testing.assert_allclose(dx, np.delete(dx_gov, np.arange(gov.start, gov.stop)), rtol=1e-12, atol=1e-12)
    assert abs(dx_gov[gov.start]) > 1e-3  # where the governor would act


def test_the_built_in_cases_state_their_governors():
    for name in ("rps", "cps", "rps-farm"):
        case = load_case(name)
        for g in case.generators:
            if g.kind == "sg":
                assert g.overrides("governor") == {}, (name, g.name)  # on, at the defaults
                assert "governor" in case.to_dict()["generators"][case.generator_index(g.name)]


def test_the_blocks_of_each_kind_are_the_documented_ones():
    assert GENERATOR_BLOCKS == {"sg": ("params", "exciter", "pss", "governor"),
                                "dfig": ("params", "rsc", "converter", "frt")}


@pytest.mark.parametrize("name", ["rps", "cps", "rps-farm"])
def test_a_case_pickles_and_builds_the_same_plant_after_the_round_trip(name):
    case = load_case(name)
    back = pickle.loads(pickle.dumps(case))
    assert back == case and hash(back) == hash(case) and back.to_dict() == case.to_dict()
    assert back.generators[0].blocks == case.generators[0].blocks
    if name != "rps-farm":  # (the farm plant is the slowest to build; its case round trip is checked above)
        np.testing.assert_array_equal(Plant.from_case(back).x0, Plant.from_case(case).x0)


def test_a_changed_case_pickles_with_its_blocks():
    case = load_case("rps").replace_generator("SG1", governor=None, exciter={"ka": 50.0})
    back = pickle.loads(pickle.dumps(case))
    assert back.generator("SG1").overrides("governor") is None
    assert back.generator("SG1").overrides("exciter") == {"ka": 50.0}
    assert Plant.from_case(back).sg_units[0].ep.ka == 50.0


@pytest.mark.parametrize("slip", [-0.2, -0.1, 0.0, 0.1, 0.2])
def test_the_slip_fixed_point_stops_when_the_choke_loss_repeats(slip):
    plant = Plant.from_case("rps", slip=slip)
    # the loss contracts by ~1e-3 per pass: a handful of passes, not the iteration limit
    assert 1 <= plant.slip_iterations <= 6 < Plant.SLIP_MAX_ITER
    # the slip is then as exact as the power flow (its 1e-10 pu tolerance), not better
    assert abs(plant.slip0[0] - slip) < 1e-11


def test_the_documented_slip_tolerance_is_the_code_s():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "envs" / "README.md").read_text()
    assert f"CHOKE_LOSS_TOL = {Plant.CHOKE_LOSS_TOL:g}" in text
    assert "1e-13" not in text.split("### State layout")[0]


def _x0_in_worker(case):
    return Plant.from_case(case).x0


def test_a_case_is_sent_to_a_worker_process_and_builds_the_same_plant_there():
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    case = load_case("rps").replace_generator("SG2", governor=None)
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:  # the case crosses by pickle
        x0 = pool.submit(_x0_in_worker, case).result(timeout=120)
    np.testing.assert_array_equal(x0, Plant.from_case(case).x0)
