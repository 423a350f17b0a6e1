"""The SG machine model chosen in the case: ``params.model`` ("subtransient" default, or
"one-axis"), what each builds, and the parameters each reads."""
import pickle

import numpy as np
import pytest

from envs.case import case_from_dict, load_case
from envs.errors import CaseError
from envs.system import Plant


@pytest.fixture(scope="module")
def rps_dict():
    return load_case("rps").to_dict()


def _edit(d, edit):
    d = pickle.loads(pickle.dumps(d))
    edit(d)
    return d


def test_the_paper_cases_build_subtransient_machines_and_one_axis_is_an_option():
    plant = Plant.from_case("rps")
    assert all(u.p.model == "subtransient" for u in plant.sg_units)
    names = plant.layout.names
    for s in ("delta", "Eq", "omega", "Ed", "psi1d", "psi2q"):
        assert f"SG1.{s}" in names
    one = Plant.from_case(load_case("rps").replace_generator("SG1", params={"model": "one-axis"}))
    assert one.sg_units[0].p.model == "one-axis" and one.sg_units[1].p.model == "subtransient"
    assert "SG1.Ed" not in one.layout.names and "SG2.Ed" in one.layout.names
    assert one.x0.size == plant.x0.size - 3
    for p in (plant, one):   # each a steady state of the compiled plant
        assert np.max(np.abs(p.rhs(0.0, p.x0))) < 1e-8


@pytest.mark.parametrize("edit, msg", [
    (lambda d: d["generators"][0].update(params={"model": "two-axis"}), "SGParams.model must be one of"),
    (lambda d: d["generators"][0].update(params={"model": 1.0}), "generators[0].params.model: expected a string"),
    (lambda d: d["generators"][0].update(params={"model": "one-axis", "xdpp": 0.2}),
     "generators[0].params.xdpp: a parameter of the 'subtransient' SG model, which model 'one-axis' does not read"),
    (lambda d: d["generators"][0].update(params={"Xdpp": 0.35}), "expected xdpp <= xdp"),
])
def test_a_bad_model_choice_is_rejected(rps_dict, edit, msg):
    with pytest.raises(CaseError) as exc:
        case_from_dict(_edit(rps_dict, edit))
    assert msg in str(exc.value)


def test_a_subtransient_parameter_is_read_by_the_plant():
    base = Plant.from_case("rps")
    plant = Plant.from_case(load_case("rps").replace_generator("SG1", params={"Tq0pp": 0.07}))
    assert plant.sg_units[0].p.tq0pp == 0.07 and base.sg_units[0].p.tq0pp == 0.05
    i = base.layout.index("SG1.psi2q")
    J0, J1 = base.jacobian(), plant.jacobian()
    assert J1[i, i] == pytest.approx(J0[i, i] * 0.05 / 0.07, rel=1e-6)
