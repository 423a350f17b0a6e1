"""The study figures of ``reproduce`` have no overlapping text: every tick label, axis label,
offset text and title of every panel and the figure's own texts (its suptitle) are measured in the
rendered figure (drawn from the committed reference metrics; the mppt figure from a short run) and
no two of their boxes may intersect."""
import json
from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")
from matplotlib.figure import Figure  # noqa: E402

REF = Path(__file__).resolve().parent.parent / "runs" / "reference"


def _texts(fig):
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    out = []
    for ax in fig.axes:
        items = []
        for labels, ticks, (lo, hi) in ((ax.get_xticklabels(), ax.get_xticks(), sorted(ax.get_xlim())),
                                        (ax.get_yticklabels(), ax.get_yticks(), sorted(ax.get_ylim()))):
            # the labels that are drawn: ticks inside the view interval
            items += [t for t, v in zip(labels, ticks) if t.get_text() and lo <= v <= hi]
        items += [t for t in (ax.title, ax.xaxis.label, ax.yaxis.label, ax.xaxis.get_offset_text(),
                              ax.yaxis.get_offset_text()) if t.get_text()]
        out += [(t.get_text(), t.get_window_extent(r)) for t in items]
    out += [(t.get_text(), t.get_window_extent(r)) for t in fig.texts if t.get_text()]   # suptitle, figure texts
    return out


@pytest.fixture
def overlaps(monkeypatch):
    """Every figure saved during the test: the pairs of its texts whose boxes intersect."""
    found = []
    save = Figure.savefig

    def check(self, *a, **k):
        out = save(self, *a, **k)
        boxes = _texts(self)
        found.extend((s, t) for i, (s, a_) in enumerate(boxes) for t, b in boxes[i + 1:] if a_.overlaps(b))
        return out

    monkeypatch.setattr(Figure, "savefig", check)
    return found


def test_cct_figure_has_no_overlapping_text(tmp_path, overlaps):
    from trainers.studies import cct as C

    C.plot_cct(json.loads((REF / "cct" / "metrics.json").read_text())["results"], tmp_path / "cct.png")
    assert not overlaps, overlaps


def test_fault_metric_figures_have_no_overlapping_text(tmp_path, overlaps):
    from trainers.studies.fault_report import plot_metrics_vs_resistance

    table = json.loads((REF / "fault" / "metrics.json").read_text())["table"]
    for scen, by_ctrl in table.items():
        plot_metrics_vs_resistance(by_ctrl, scen, tmp_path / f"{scen}.png")
    assert not overlaps, overlaps


def test_fault_response_figures_have_no_overlapping_text(tmp_path, overlaps):
    """The fault responses, the full run and the zoomed transient, from a short PI run."""
    from trainers.studies import fault as F

    cfg = F.FaultConfig(scenarios=(("L3-1", 0.1),), resistances=(0.02,), duration=0.6, controllers=("pi",))
    m = F.run_fault(cfg, tmp_path)
    assert {"fault_L3-1_S+0.10.png", "fault_L3-1_S+0.10_zoom.png"} <= set(m["figures"])
    assert not overlaps, overlaps


def test_eig_figures_have_no_overlapping_text(tmp_path, overlaps):
    from trainers.studies.eig_report import plot_eigs

    m = json.loads((REF / "eig" / "metrics.json").read_text())
    rows = sorted(m["per_slip"], key=lambda r: -r["slip"])
    for mode in ("dominant", "dfig"):
        plot_eigs(rows, m["config"]["controllers"], tmp_path / f"eig_{mode}.png", mode, f"{mode} eigenvalue over slip")
    assert not overlaps, overlaps


def test_soak_figure_has_no_overlapping_text(tmp_path, overlaps):
    from trainers.studies import soak

    m = json.loads((REF / "soak" / "metrics.json").read_text())
    soak._figure(m["runs"], tuple(m["summary"]), tmp_path / "soak.png")
    assert not overlaps, overlaps


def test_mppt_run_figure_has_no_overlapping_text(tmp_path, overlaps, monkeypatch):
    """The figure of an ADM-MPC run (0.3 s, drawn from the run's own history): no overlapping
    text, the weight legend names each model's slip, the Vdc axis is in plain volts (no offset)."""
    from trainers.experiments import PlantConfig, RunConfig, TuningConfig, run_controller
    from trainers.studies.mppt import MPPTConfig

    seen = []
    save = Figure.savefig

    def record(self, *a, **k):
        out = save(self, *a, **k)
        seen.append({ax.get_ylabel(): ax for ax in self.axes})
        return out

    monkeypatch.setattr(Figure, "savefig", record)
    cfg = MPPTConfig(plant=PlantConfig(duration=0.3), run=RunConfig(logdir=str(tmp_path), log_every=5, figures=True),
                     tuning=TuningConfig(enabled=False))
    rec = run_controller("adm", cfg)
    assert (rec.run_dir / "figure.png").exists()
    assert not overlaps, overlaps
    (axes,) = seen
    slips = rec.metrics["bank"]["slips"]
    assert [t.get_text() for t in axes["weight"].get_legend().get_texts()] == [f"S = {s:+.2f}" for s in slips]
    assert axes["Vdc (V)"].yaxis.get_offset_text().get_text() == ""
