"""The compiled plant kernel equals the same functions run as plain Python (``NUMBA_DISABLE_JIT=1``).

One process computes, with numba disabled, the right-hand side and the measurements of several
plants at random states (both network configurations of a line fault), and ``Plant.advance``
over control intervals in which the fault switches the network, with a varying action, up to an
episode's termination inside an interval; this process computes the same with the compiled
kernel. Every component equation, the network solve, the RK4 stages and the termination test are
the same source in both, so the figures agree to rounding (the compiled libm and the LU's
summation order).
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PLANTS = [("rps", None), ("cps", None), ("rps", ["WF"]), ("rps", ["SG2"]), ("rps-frt", None), ("rps-frt", ["WF"])]
"""(case, external generators); ``-frt``: the case with the DFIG's fault ride-through on, its
chopper levels lowered so that it switches in the runs."""

SCRIPT = r"""
import json, sys
import numpy as np
import envs.plant_kernel as kernel
from envs.case import load_case
from envs.faults import BusFault, LineFault
from envs.system import Plant

FRT = {"enabled": True, "vdc_chopper_on": 0.9995, "vdc_chopper_off": 0.995, "p_chopper": 0.05}

def case(name):
    return load_case("rps").replace_generator("WF", frt=FRT) if name == "rps-frt" else name

def run(perturb=1.0):
    out = {}
    for name, external in json.loads(sys.argv[1]):
        plant = Plant.from_case(case(name), external=external)
        plant.set_events([LineFault("L3-1", t_on=0.1, t_clear=0.2)])
        rng = np.random.default_rng(7)
        act = None if not plant.action_names else plant.action0 + rng.normal(size=plant.action0.size) * 0.05
        plant.set_wind_speed(plant.wind_speed0 * 1.05 * perturb)
        rows = []
        for t in (0.0, 0.15):
            for _ in range(3):
                x = plant.x0 + rng.normal(size=plant.x0.size) * 0.05
                rows.append(np.concatenate([plant.rhs(t, x, act), plant.measure_flat(t, x, act)]))
        out[f"{name}-{external}-rhs"] = np.array(rows)
    # advance: a fault switching inside an interval, a varying action, then a DC-link collapse
    # raised to 0.96 pu ends the run inside an interval (after the first non-terminating steps)
    class Strict(Plant):
        VDC_COLLAPSE = 0.96
    for cls, tag in ((Plant, "fault"), (Strict, "stop")):
        plant = cls.from_case("rps", slip=0.1, external=["WF"])
        plant.set_events([LineFault("L4", t_on=0.0305, t_clear=0.0555)])
        plant.set_wind_speed(plant.wind_speed0 * perturb)
        x, t, traj = plant.x0.copy(), 0.0, []
        for k in range(80):
            a = plant.action0 * (1.0 + 0.2 * np.sin(0.3 * k))
            t, x = plant.advance(x, t, (k + 1) * 1e-3, 5e-4, a)
            traj.append(np.concatenate([[t], x]))
            if plant.terminates(x):
                break
        out[f"advance-{tag}"] = np.array(traj)
    # fault ride-through: a bolted fault fires the crowbar, the chopper toggles, the PI and an
    # external action (at the MPC's box corner, beyond the Vdc limit) alike
    for external in (None, ["WF"]):
        plant = Plant.from_case(case("rps-frt"), external=external)
        plant.set_events([BusFault("B4", t_on=0.004, t_clear=0.03)])
        plant.set_wind_speed(plant.wind_speed0 * perturb)
        a = None if external is None else np.array([0.5, -0.5])
        x, t, traj = plant.x0.copy(), 0.0, []
        for k in range(40):
            t, x = plant.advance(x, t, (k + 1) * 2e-3, 1e-3, a)
            traj.append(np.concatenate([[t], x, plant.measure_flat(t, x, a)]))
        out[f"advance-frt-{external}"] = np.array(traj)
    out["compiled"] = np.array(hasattr(kernel.plant_advance, "py_func"))   # a numba dispatcher, not Python
    return out

np.savez(sys.argv[2], **run(float(sys.argv[3])))
"""


def _run(tmp_path, jit: bool, perturb: float = 1.0):
    env = dict(os.environ, PYTHONPATH=ROOT)
    env["NUMBA_DISABLE_JIT"] = "0" if jit else "1"
    path = tmp_path / f"{'jit' if jit else 'py'}.npz"
    subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(PLANTS), str(path), repr(perturb)], check=True,
                   env=env, cwd=ROOT, timeout=600)
    return dict(np.load(path))


@pytest.fixture(scope="module")
def python_run(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("kernel"), jit=False)


def _compare(a, b):
    """Every figure of the two runs equal within 1e-12 (the ``compiled`` flags aside)."""
    a = {k: v for k, v in a.items() if k != "compiled"}
    b = {k: v for k, v in b.items() if k != "compiled"}
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].shape == b[k].shape, k
        np.testing.assert_allclose(a[k], b[k], rtol=1e-12, atol=1e-12 * max(1.0, np.abs(b[k]).max()), err_msg=k)


def test_compiled_kernel_equals_its_python_form(tmp_path, python_run):
    """rhs, measurements and ``advance`` (faulted interval with a topology switch, varying
    action, termination inside an interval): compiled equal to plain Python within 1e-12."""
    compiled = _run(tmp_path, jit=True)
    assert compiled["compiled"] and not python_run["compiled"]   # the two runs differ in kind
    _compare(compiled, python_run)
    stop = python_run["advance-stop"]
    assert stop.shape[0] < 80 and abs(stop[-1, 0] / 1e-3 - round(stop[-1, 0] / 1e-3)) > 1e-6  # stopped mid-interval
    assert np.abs(python_run["advance-fault"][-1, 1:] - python_run["advance-fault"][0, 1:]).max() > 1e-3
    frt = [python_run[f"advance-frt-{ext}"] for ext in ("None", "['WF']")]
    assert all(r[:, -2].max() == 1.0 and r[:, -2].min() == 0.0 for r in frt)   # the crowbar switched
    assert frt[1][:, -1].max() == 1.0 and frt[1][:, -1].min() == 0.0            # the chopper too


def test_the_kernel_comparison_sees_a_one_part_in_1e10_change(tmp_path, python_run):
    """The comparison above fails when one side's input moves by 1e-10 (the wind speed)."""
    perturbed = _run(tmp_path, jit=True, perturb=1.0 + 1e-10)
    with pytest.raises(AssertionError):
        _compare(perturbed, python_run)


def test_advance_takes_the_steps_of_the_generic_integrator():
    """``Plant.advance`` over 0.1 s with a line fault switching inside a step interval equals the
    last point of ``envs.integrate.integrate`` on ``segment_rhs`` (same segments, steps, RK4)."""
    from envs.faults import LineFault
    from envs.integrate import integrate
    from envs.system import Plant

    plant = Plant.from_case("rps", slip=0.1, external=["WF"])
    plant.set_events([LineFault("L4", t_on=0.0305, t_clear=0.0555)])
    a = plant.action0 * 1.02
    t, x = plant.advance(plant.x0, 0.0, 0.1, 1e-3, a)
    ts, xs = integrate(lambda ta, tb: plant.segment_rhs(ta, tb, a), plant.x0, 0.0, 0.1, 1e-3,
                       breakpoints=plant.switching_times)
    assert t == ts[-1] == 0.1
    np.testing.assert_array_equal(x, xs[-1])
    assert np.abs(x - plant.x0).max() > 1e-3


def test_the_compiled_cache_is_keyed_by_every_compiled_module():
    """An edit of any one compiled module (here the DFIG's) moves the cache folder, so the plant
    kernel is never served from a cache compiled against an older component equation."""
    from envs.scalar import COMPILED_MODULES, _module_sources, cache_dir

    src = _module_sources()
    here = cache_dir(src, base="b")
    i = COMPILED_MODULES.index("dfig")
    edited = src[:i] + [src[i] + b"\n# edit\n"] + src[i + 1:]
    assert cache_dir(edited, base="b") != here and cache_dir(list(src), base="b") == here
    assert set(COMPILED_MODULES) >= {"dfig", "rsc_pi", "converter", "turbine", "sg", "sg_controls",
                                     "stator_network", "integrate", "plant_kernel"}
