"""The eig study's tables and figure, and the paper's Fig. 4 numbers they are compared with."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence


#: The paper's numbers for Fig. 4 (Sec. 4.1 text; the figure itself is missing from our copy).
#: ``re`` real part (1/s), ``zeta`` damping ratio; None where the text gives nothing.
PAPER_FIG4 = {
    "pi": {"all": {"re_range": (-0.6, -0.5), "zeta_range": (0.08, 0.10)}},
    "adm": {0.2: {"re": -1.04, "zeta": 0.1783}, -0.2: {"re": -1.44, "zeta": 0.2698}, -0.02: {"zeta": 0.2020}},
    "bdm": {-0.02: {"zeta": 0.2154}},
}


# ----------------------------------------------------------------------------- the study
def paper_row(kind: str, slip: float) -> dict:
    """The paper's number for (controller, slip) with what follows from it (``im`` from re and zeta)."""
    if kind == "pi":
        return {"text": "re -0.5..-0.6, zeta 0.08..0.10 (all slips)"}
    row = PAPER_FIG4.get(kind, {}).get(round(float(slip), 4))
    if not row:
        return {"text": ""}
    out = dict(row)
    if "re" in row and "zeta" in row:
        re_, z = row["re"], row["zeta"]
        out["im"] = abs(re_) * math.sqrt(1 - z * z) / z      # from zeta = -re/|lambda|
        out["text"] = f"{re_:.2f} +/- {out['im']:.2f}j, zeta {z:.4f}"
    else:
        out["text"] = f"zeta {row['zeta']:.4f}"
    return out


LABELS = {"pi": "PI", "bdm": "BDM-MPC", "adm": "ADM-MPC", "rotor_voltage_held": "rotor voltage held (reference)"}


def eig_table(results: Sequence[dict], controllers: Sequence[str], mode: str = "dominant") -> str:
    """Markdown table of one mode kind (``dominant``, ``least_damped``, ``dfig``) over slip."""
    head = "| slip | controller | eigenvalue (1/s) | f (Hz) | damping | top states | paper (Sec. 4.1) |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    for r in results:
        for k in controllers:
            if k not in r:
                continue
            m = r[k].get(mode)
            pap = paper_row(k, r["slip"])["text"] if mode == "dominant" else ""
            if m is None:
                lines.append(f"| {r['slip']:+.3f} | {LABELS[k]} | none in band | | | | {pap} |")
                continue
            re_, im = m["eigenvalue"]
            tops = ", ".join(f"{n} {p:.2f}" for n, p in m["participation"][:2])
            if r[k].get("max_real", 0.0) > 1e-6:      # say so when the whole system is unstable
                tops += f" (system UNSTABLE: max Re {r[k]['max_real']:+.3f} 1/s)"
            lines.append(f"| {r['slip']:+.3f} | {LABELS[k]} | {re_:.4f} {im:+.4f}j | {m['frequency_hz']:.3f} | "
                         f"{m['damping']:.4f} | {tops} | {pap} |")
    return "\n".join(lines)


def frame_table(results: Sequence[dict], controllers: Sequence[str]) -> str:
    """Markdown table: each MPC's modes with and without the voltage-oriented frame's feedback.

    For the dominant, least-damped and DFIG modes: the study's linearisation (``frame``) next to
    ``other_linearisation``. ``adapter`` = with the rotation feedback (:func:`adapter_linear_map`),
    ``controller`` = the controller alone (:func:`controller_affine_map`).
    """
    def cell(m):
        if m is None:
            return "none"
        re_, im = m["eigenvalue"]
        return f"{re_:.3f} {im:+.3f}j ({m['damping']:.4f})"

    lines = ["| slip | controller | mode | with frame feedback | controller alone (no frame feedback) |",
             "|---|---|---|---|---|"]
    for r in results:
        for k in controllers:
            if k not in ("bdm", "adm") or k not in r or "other_linearisation" not in r[k]:
                continue
            main, oth = r[k], r[k]["other_linearisation"]
            w, wo = (main, oth) if main.get("frame") == "adapter" else (oth, main)
            for mode in ("dominant", "least_damped", "dfig"):
                lines.append(f"| {r['slip']:+.3f} | {LABELS[k]} | {mode} | {cell(w.get(mode))} | {cell(wo.get(mode))} |")
    return "\n".join(lines)


def plot_eigs(results: Sequence[dict], controllers: Sequence[str], path: Path, mode: str = "dominant",
              title: str = "", dpi: int = 80):
    """The chosen mode of every slip in the complex plane (Fig. 4 style: x PI, square BDM, dot ADM)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = {"pi": dict(marker="x", color="k", s=40), "bdm": dict(marker="s", facecolors="none", edgecolors="tab:blue", s=46),
             "adm": dict(marker="o", color="tab:red", s=14)}
    fig, ax = plt.subplots(figsize=(5.2, 3.8), dpi=dpi)
    for k in controllers:
        pts = [(r["slip"], r[k][mode]["eigenvalue"]) for r in results if k in r and r[k].get(mode)]
        if not pts:
            continue
        ax.scatter([p[1][0] for p in pts], [p[1][1] for p in pts], label=LABELS[k], **style[k])
    # paper's ADM-MPC points where the text gives re and zeta
    pp = [(s, paper_row("adm", s)) for s in (0.2, -0.2)]
    ax.scatter([p["re"] for _, p in pp], [p["im"] for _, p in pp], marker="o", facecolors="none", edgecolors="tab:gray",
               s=40, label="paper ADM-MPC (S = +-0.2, from re and zeta)")
    # the paper's PI cluster: re -0.6..-0.5 with zeta 0.08..0.10 -> |im| = |re| sqrt(1 - z^2) / z
    ims = [abs(r) * math.sqrt(1 - z * z) / z for r in (-0.6, -0.5) for z in (0.08, 0.10)]
    from matplotlib.patches import Rectangle

    ax.add_patch(Rectangle((-0.6, min(ims)), 0.1, max(ims) - min(ims), color="0.8", zorder=0,
                           label="paper PI (re -0.6..-0.5, zeta 0.08..0.10)"))
    ax.set_xlabel("real part (1/s)")
    ax.set_ylabel("imaginary part (rad/s)")
    ax.grid(True, lw=0.3)
    ax.set_title(title or f"{mode} eigenvalue over slip", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    return fig
