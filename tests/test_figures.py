"""The study figures of ``reproduce`` have no overlapping text: every tick label, axis label and
title of every panel is measured in the rendered figure (drawn from the committed reference
metrics) and no two of their boxes may intersect."""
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
        items += [t for t in (ax.title, ax.xaxis.label, ax.yaxis.label) if t.get_text()]
        out += [(t.get_text(), t.get_window_extent(r)) for t in items]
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
