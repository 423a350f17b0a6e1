"""TensorBoard reads a run at a glance: each loop's set point and output as two series of one
chart, one chart of the weights by slip, a section titled by the controller, one quantity and
unit per chart with the step's length in simulated seconds, an HParams entry with the RMS
tracking errors, real wall times. Checked on the event files of a finished ADM-MPC and PI run
and through a real TensorBoard's HTTP API (``tensorboard --logdir`` in a subprocess, ~2 s)."""
from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time
import urllib.request
import warnings
from pathlib import Path

import numpy as np
import pytest

from trainers.experiments import PlantConfig, RunConfig, TuningConfig, run_controller
from trainers.studies.mppt import MPPTConfig
from trainers.logger import HPARAM_METRICS, OUTPUT_RUN, SETPOINT_RUN, read_scalars, weight_run

warnings.filterwarnings("ignore", category=UserWarning)

DT = 0.01


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An ADM-MPC and a PI run of 0.2 s (10 ms, a log every 5 samples) in one log folder, with
    the real time before and after."""
    logdir = tmp_path_factory.mktemp("tb")
    cfg = MPPTConfig(plant=PlantConfig(duration=0.2, control_dt=DT),
                     run=RunConfig(logdir=str(logdir), log_every=5, checkpoint_every_s=0.0, figures=False),
                     tuning=TuningConfig(enabled=False))
    t0 = time.time()
    recs = {kind: run_controller(kind, cfg) for kind in ("adm", "pi")}
    return {"logdir": logdir / "mppt", "recs": recs, "t0": t0, "t1": time.time()}


def _events(folder: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder), size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


def _layout(folder: Path) -> dict:
    """The run's custom-scalars layout as ``{category: {chart title: [tag regexes]}}``."""
    from tensorboard.plugins.custom_scalar import layout_pb2

    (ev,) = _events(folder).Tensors("custom_scalars__config__")
    layout = layout_pb2.Layout.FromString(ev.tensor_proto.string_val[0])
    return {c.title: {ch.title: list(ch.multiline.tag) for ch in c.chart} for c in layout.category}


def _all_tags(folder: Path) -> dict:
    """``{(sub-run, tag): [(step, value)]}`` of the run folder and its sub-runs ("" = the run)."""
    out = {("", t): pts for t, pts in read_scalars(folder).items()}
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and any(p.glob("events.out.tfevents.*"))):
        out.update({(sub.name, t): pts for t, pts in read_scalars(sub).items()})
    return out


def _matches(regexes, tags):
    return {key for key in tags if any(re.search(rx, key[1]) for rx in regexes)}


def test_each_loop_pairs_set_point_and_output_in_the_controller_section(runs):
    """The ADM-MPC run's section is titled ADM-MPC and the PI run's PI; in it the P, Q and MPPT
    charts each match exactly two series, the set point (sub-run setpoint) and the output (sub-run
    output), whose values are the run's own set-point and output tags."""
    for kind, title in (("adm", "ADM-MPC"), ("pi", "PI")):
        folder = runs["recs"][kind].run_dir
        layout, tags = _layout(folder), _all_tags(folder)
        assert title in layout and not ({"ADM-MPC", "PI"} - {title}) & set(layout), layout.keys()
        for loop, ref, out in (("p", "tracking/p_ref", "tracking/p_out"), ("q", "tracking/q_ref", "tracking/q_out"),
                               ("p_mppt", "plant/pref", "plant/p_total")):
            (chart,) = [rx for name, rx in layout[title].items() if _matches(rx, {("", f"tracking/{kind}/{loop}")})]
            assert _matches(chart, tags) == {(SETPOINT_RUN, f"tracking/{kind}/{loop}"),
                                             (OUTPUT_RUN, f"tracking/{kind}/{loop}")}, loop
            np.testing.assert_array_equal(tags[(SETPOINT_RUN, f"tracking/{kind}/{loop}")], tags[("", ref)])
            np.testing.assert_array_equal(tags[(OUTPUT_RUN, f"tracking/{kind}/{loop}")], tags[("", out)])


def test_one_weights_chart_with_a_series_per_model_slip(runs):
    """ADM-MPC: one chart matches the weights, one series per bank model in the sub-run named by
    its slip, with the values of ``weights/model_<j>``; the PI run has no weights chart."""
    rec = runs["recs"]["adm"]
    slips = rec.metrics["bank"]["slips"]
    layout, tags = _layout(rec.run_dir), _all_tags(rec.run_dir)
    charts = [rx for rx in layout["ADM-MPC"].values() if _matches(rx, {("", "weights/adm")})]
    assert len(charts) == 1 and len(slips) == 5
    assert _matches(charts[0], tags) == {(weight_run(j, s), "weights/adm") for j, s in enumerate(slips)}
    assert weight_run(0, slips[0]) == f"model_0_slip_{slips[0]:+.2f}"
    for j, s in enumerate(slips):
        np.testing.assert_array_equal(tags[(weight_run(j, s), "weights/adm")], tags[("", f"weights/model_{j}")])
    pi = _layout(runs["recs"]["pi"].run_dir)
    assert not any(_matches(rx, {("", "weights/pi"), ("", "weights/model_0")}) for c in pi.values() for rx in c.values())


def test_one_quantity_per_chart_and_the_step_in_simulated_seconds(runs):
    """Vdc (V) has a chart of its own, the terminal voltage (pu) another; every chart title states
    the step's length (the control interval) in simulated seconds; the chart of every logged
    tag exists."""
    folder = runs["recs"]["adm"].run_dir
    layout, tags = _layout(folder), _all_tags(folder)
    charts = [(title, rx) for cat in layout.values() for title, rx in cat.items()]
    assert all(f"step = {DT:g} s simulated" in title for title, _ in charts)
    (vdc,) = [rx for _, rx in charts if ("", "plant/vdc") in _matches(rx, tags)]
    assert _matches(vdc, tags) == {("", "plant/vdc")}
    (vt,) = [rx for _, rx in charts if ("", "plant/vt") in _matches(rx, tags)]
    assert _matches(vt, tags) == {("", "plant/vt")}
    shown = set().union(*(_matches(rx, tags) for _, rx in charts))
    hidden = {t for sub, t in tags if sub == "" and ("", t) not in shown}
    # the paired tags are drawn through their sub-runs
    assert hidden <= {"tracking/p_ref", "tracking/p_out", "tracking/q_ref", "tracking/q_out", "plant/pref",
                      "plant/p_total"} | {f"weights/model_{j}" for j in range(5)}, hidden


def test_hparams_entry_is_the_config_with_the_rms_errors(runs):
    """Each run has one HParams session: its configuration's dotted keys (the controller kind among
    them) and the metrics p_rmse, q_rmse, whose last logged values are the run's metrics."""
    from tensorboard.plugins.hparams import metadata

    for kind, rec in runs["recs"].items():
        acc = _events(rec.run_dir)
        content = acc.PluginTagToContent("hparams")
        start = metadata.parse_session_start_info_plugin_data(content[metadata.SESSION_START_INFO_TAG])
        assert start.hparams["controller"].string_value == start.hparams["controller.kind"].string_value == kind
        assert start.hparams["plant.duration"].number_value == 0.2
        exp = metadata.parse_experiment_plugin_data(content[metadata.EXPERIMENT_TAG])
        assert [m.name.tag for m in exp.metric_infos] == list(HPARAM_METRICS)
        scal = read_scalars(rec.run_dir)
        for tag, key in zip(HPARAM_METRICS, ("p_rmse", "q_rmse")):
            assert scal[tag][-1][1] == pytest.approx(rec.metrics[key], rel=1e-6), (kind, tag)


def test_scalar_events_carry_the_real_wall_time(runs):
    """Every scalar event's wall time lies between the real times before and after the runs (the
    simulated time, 0-0.2 s, would be decades off)."""
    for rec in runs["recs"].values():
        for sub in ("", SETPOINT_RUN):
            acc = _events(rec.run_dir / sub)
            walls = [e.wall_time for t in acc.Tags()["scalars"] for e in acc.Scalars(t)]
            assert walls and runs["t0"] <= min(walls) and max(walls) <= runs["t1"]


# ---- a real TensorBoard on the finished runs -----------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, body: dict | None = None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"} if data else {})
    with urllib.request.urlopen(req, timeout=10) as resp:
        return json.loads(resp.read())


@pytest.fixture(scope="module")
def tensorboard(runs):
    """``tensorboard --logdir`` on the runs' log folder (loopback, a free port), killed at the end;
    yields its base URL once it serves the layout of both runs."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "tensorboard.main", "--logdir", str(runs["logdir"]),
                             "--host", "127.0.0.1", "--port", str(port), "--load_fast", "false",
                             "--reload_interval", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"tensorboard exited with {proc.returncode}: {proc.stderr.read().decode()[-2000:]}")
            try:
                titles = {c["title"] for c in _get(f"{base}/data/plugin/custom_scalars/layout").get("category", [])}
                if {"ADM-MPC", "PI"} <= titles:
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("tensorboard did not serve the layout of both runs within 120 s")
            time.sleep(0.5)
        yield base
    finally:
        proc.kill()
        proc.wait(timeout=30)
        proc.stderr.close()


def test_real_tensorboard_serves_the_paired_charts_weights_and_hparams(runs, tensorboard):
    """Through TensorBoard's HTTP API: the ADM-MPC and PI sections with their P set-point/output
    charts, the ADM-MPC weights chart, the sub-runs that hold the two series and the weights
    (scalars/tags), and an HParams session per run with the RMS errors as metric values."""
    layout = {c["title"]: {ch["title"]: ch["multiline"]["tag"] for ch in c["chart"]}
              for c in _get(f"{tensorboard}/data/plugin/custom_scalars/layout")["category"]}
    tags = _get(f"{tensorboard}/data/plugin/scalars/tags")
    adm, pi = (runs["recs"][k].run_dir.name for k in ("adm", "pi"))
    served = {(run, tag) for run, by_tag in tags.items() for tag in by_tag}
    for kind, title, name in (("adm", "ADM-MPC", adm), ("pi", "PI", pi)):
        (p_chart,) = [rx for t, rx in layout[title].items() if t.startswith("P (pu): set point and output")]
        assert {(r, t) for r, t in served if any(re.search(x, t) for x in p_chart)} == {
            (f"{name}/{SETPOINT_RUN}", f"tracking/{kind}/p"), (f"{name}/{OUTPUT_RUN}", f"tracking/{kind}/p")}
    (w_chart,) = [rx for t, rx in layout["ADM-MPC"].items() if t.startswith("weights")]
    slips = runs["recs"]["adm"].metrics["bank"]["slips"]
    assert {(r, t) for r, t in served if any(re.search(x, t) for x in w_chart)} == {
        (f"{adm}/{weight_run(j, s)}", "weights/adm") for j, s in enumerate(slips)}

    exp = _get(f"{tensorboard}/data/plugin/hparams/experiment", {"experimentName": ""})
    names = [h["name"] for h in exp["hparamInfos"]]
    assert names[0] == "controller" and "controller.kind" in names    # the kind is the first column
    assert [m["name"]["tag"] for m in exp["metricInfos"]] == list(HPARAM_METRICS)
    groups = _get(f"{tensorboard}/data/plugin/hparams/session_groups",
                  {"experimentName": "", "startIndex": 0, "sliceSize": 100,
                   "allowedStatuses": ["STATUS_UNKNOWN", "STATUS_SUCCESS", "STATUS_FAILURE", "STATUS_RUNNING"],
                   "colParams": [{"hparam": "controller.kind"}] + [{"metric": {"tag": m}} for m in HPARAM_METRICS]})
    by_run = {s["name"]: s for g in groups["sessionGroups"] for s in g["sessions"]}
    assert set(by_run) == {adm, pi}
    for kind, name in (("adm", adm), ("pi", pi)):
        vals = {m["name"]["tag"]: m["value"] for m in by_run[name]["metricValues"]}
        assert vals["tracking/p_rmse"] == pytest.approx(runs["recs"][kind].metrics["p_rmse"], rel=1e-6)


def test_study_figures_are_images_of_the_run(tmp_path):
    """``torchmpc run cct`` (one controller, two evaluations) adds its saved figure as an image
    holding the PNG file's bytes."""
    from trainers.cli import main

    rc = main(["run", "cct", "--controller", "avr-pss", "--logdir", str(tmp_path), "--set", "max_evaluations=2",
               "--set", "post_fault_window=0.5", "--set", "sensitivity_sg3_mw=null"])
    assert rc == 0
    (folder,) = (tmp_path / "cct").iterdir()
    (img,) = _events(folder).Images("cct/cct")
    assert img.encoded_image_string == (folder / "cct.png").read_bytes()
