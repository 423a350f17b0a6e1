"""The fault study's per-run metrics (:func:`fault_metrics`), figures and table.

The metrics are documented in :mod:`trainers.studies.fault`; every name is importable from there.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


#: controller names as printed in tables and figures
LABELS = {"pi": "PI", "avr-pss": "AVR+PSS", "bdm": "BDM-MPC", "adm": "ADM-MPC",
          "bdm-eq38": "BDM-MPC (Eq. 38)", "adm-eq38": "ADM-MPC (Eq. 38)",
          "bdm-trk38": "BDM-MPC (tracking, Eq. 38 structure)", "adm-trk38": "ADM-MPC (tracking, Eq. 38 structure)"}


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------
def _dfig_name(traj) -> str:
    for g, k in zip(traj.gen_names, traj.gen_kinds):
        if k == "dfig":
            return g
    raise ValueError("the fault study needs a case with a DFIG")


def terminal_voltage_from_power(p, q, iq, id_):
    """The terminal-voltage vector ``Vq + j Vd`` from the terminal's power and current: Eq. 3
    (``P = Vq Iq + Vd Id``, ``Q = Vq Id - Vd Iq``) solved for ``(Vq, Vd)``; NaN where the current
    is below 1e-6 pu (no angle to take)."""
    p, q, iq, id_ = (np.asarray(a, dtype=float) for a in (p, q, iq, id_))
    i2 = iq * iq + id_ * id_
    ok = i2 > 1e-12
    den = np.where(ok, i2, 1.0)
    return np.where(ok, (p * iq + q * id_) / den, np.nan) + 1j * np.where(ok, (p * id_ - q * iq) / den, np.nan)


def eprime_in_voltage_frame(eq, ed, p, q, iq, id_):
    """``E' = E'q + j E'd`` expressed in the frame of the terminal voltage (``E' e^{-j angle(V_T)}``):
    invariant to the reference frame's rotation, so the whole system's angle drift after a fault
    does not count as a change of the machine's EMF."""
    v = terminal_voltage_from_power(p, q, iq, id_)
    return (np.asarray(eq, dtype=float) + 1j * np.asarray(ed, dtype=float)) * np.exp(-1j * np.angle(v))


def fault_metrics(traj, generator: str | None = None) -> dict[str, Any]:
    """The documented per-run metrics of one fault run (see the module docstring).

    Parameters
    ----------
    traj : envs.simulate.Trajectory
    generator : str, optional
        The DFIG whose E', terminal voltage and Vdc are measured (default: the first DFIG).
    """
    g = generator or _dfig_name(traj)
    eq = traj.state(f"{g}.Eq")
    ed = traj.state(f"{g}.Ed")
    mag = np.hypot(eq, ed)
    s = traj.summary()
    meas = traj.measurements[g]
    vt = meas["Vt"]
    vdc = meas["Vdc"]
    ev = eprime_in_voltage_frame(eq, ed, meas["Ps"], meas["Qs"], meas["Iq"], meas["Id"])
    dev = np.abs(ev - ev[0])
    return {
        "min_terminal_voltage_pu": float(np.min(vt)),
        "eprime_excursion_pu": float(np.max(np.hypot(eq - eq[0], ed - ed[0]))),
        "eprime_magnitude_excursion_pu": float(np.max(np.abs(mag - mag[0]))),
        "eprime_vt_frame_excursion_pu": float(np.nanmax(dev)) if np.isfinite(dev).any() else None,
        "peak_vdc_v": float(np.max(vdc)),
        "protection_trip_time_s": s["protection_trip_time_s"],
        "min_any_terminal_voltage_pu": s["min_terminal_voltage_pu"],
        "max_angle_spread_deg": s["max_angle_spread_deg"],
        "completed": s["completed"],
        "stop_reason": s["stop_reason"],
        "t_end_s": s["t_end_s"],
        "eprime0_pu": [float(eq[0]), float(ed[0])],
    }


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------
_STYLE = {"adm-eq38": dict(ls="-", lw=1.4, color="C3"), "bdm-eq38": dict(ls=":", lw=1.6, color="C4"),
          "adm": dict(ls="-", lw=1.4, color="C0"), "bdm": dict(ls=":", lw=1.6, color="C1"),
          "pi": dict(ls="-.", lw=1.2, color="C2"), "avr-pss": dict(ls="-.", lw=1.2, color="C2")}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def zoom_axes(axes, window: tuple[float, float], margin: float = 0.05) -> None:
    """Limit every axis to the time ``window`` (s) and its y range to the data inside it (plus
    ``margin`` of the range on each side): the fault transient at a readable scale."""
    t0, t1 = float(window[0]), float(window[1])
    if not t1 > t0:
        raise ValueError(f"zoom window: expected t0 < t1, got {window!r}")
    for ax in np.ravel(axes):
        ax.set_xlim(t0, t1)
        ys = [np.asarray(ln.get_ydata(), dtype=float)[(np.asarray(ln.get_xdata(), dtype=float) >= t0)
                                                       & (np.asarray(ln.get_xdata(), dtype=float) <= t1)]
              for ln in ax.get_lines()]
        ys = [y[np.isfinite(y)] for y in ys if y.size]
        ys = [y for y in ys if y.size]
        if ys:
            lo, hi = min(float(y.min()) for y in ys), max(float(y.max()) for y in ys)
            pad = margin * (hi - lo) if hi > lo else max(abs(hi), 1.0) * margin
            ax.set_ylim(lo - pad, hi + pad)


def plot_responses(trajs: dict[str, Any], title: str, path: Path, generator: str | None = None, dpi: int = 70,
                   window: tuple[float, float] | None = None):
    """Fig. 6-7 analogue: P, Vdc, Vt, E'q, E'd, |E'| of the DFIG, one line per controller; with
    ``window`` (s) every panel shows only that time window (:func:`zoom_axes`)."""
    plt = _plt()
    fig, axes = plt.subplots(3, 2, figsize=(9, 7.2), sharex=True)
    panels = [("Ps", "(a) stator active power Ps (pu)"), ("Vdc", "(b) DC-link voltage (V)"),
              ("Vt", "(c) terminal voltage (pu)"), ("Eq", "(d) E'q (pu)"), ("Ed", "(e) E'd (pu)"),
              ("Emag", "(f) |E'| (pu)")]
    for kind, traj in trajs.items():
        g = generator or _dfig_name(traj)
        eq = traj.state(f"{g}.Eq")
        ed = traj.state(f"{g}.Ed")
        series = {"Ps": traj.measurements[g]["Ps"], "Vdc": traj.measurements[g]["Vdc"],
                  "Vt": traj.measurements[g]["Vt"], "Eq": eq, "Ed": ed, "Emag": np.hypot(eq, ed)}
        for ax, (key, lab) in zip(axes.flat, panels):
            ax.plot(traj.t, series[key], label=LABELS.get(kind, kind), **_STYLE.get(kind, {}))
            ax.set_title(lab, fontsize=9)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
        ax.ticklabel_format(axis="y", useOffset=False, style="plain")   # Vdc in volts, not "+1.15e3"
    for ax in axes[-1]:
        ax.set_xlabel("t (s)", fontsize=8)
    if window is not None:
        zoom_axes(axes, window)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_metrics_vs_resistance(table: dict, scenario: str, path: Path, dpi: int = 70):
    """Minimum terminal voltage, the frame-invariant E' excursions (|E'|, and E' in the terminal
    voltage's frame) and peak Vdc against the fault resistance."""
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.4))
    keys = [("min_terminal_voltage_pu", "min DFIG terminal voltage (pu)"),
            ("eprime_magnitude_excursion_pu", "max ||E'(t)| - |E'(0)|| (pu)"),
            ("eprime_vt_frame_excursion_pu", "max |E'v(t) - E'v(0)| (pu),\nE' in the V_T frame"),
            ("peak_vdc_v", "peak Vdc (V)")]
    for kind, by_r in table.items():
        rs = sorted(float(r) for r in by_r)
        for ax, (k, lab) in zip(axes, keys):
            ys = [by_r[_rkey(r)].get(k) for r in rs]
            ax.plot(rs, [np.nan if y is None else y for y in ys], marker="o", label=LABELS.get(kind, kind),
                    **{kk: v for kk, v in _STYLE.get(kind, {}).items() if kk != "lw"})
            ax.set_title(lab, fontsize=9)
            ax.set_xlabel("fault resistance (pu on 100 MVA)", fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{scenario}: metrics against the fault resistance", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _rkey(r: float) -> str:
    return f"{float(r):g}"


def _end(m: dict) -> str:
    if m.get("completed", True):
        return "completed"
    reason = (m.get("stop_reason") or "stopped").split(":")[0]
    return f"stopped at {m.get('t_end_s', float('nan')):.3f} s ({reason})"


def markdown_table(metrics: dict) -> str:
    """The fault metrics as one markdown table (scenario, resistance, controller columns)."""
    lines = ["| scenario | R (pu) | controller | min Vt (pu) | max abs(abs(E')-abs(E'0)) (pu) "
             "| max abs(E'v-E'v0), V_T frame (pu) | max abs(E'-E'0), fixed frame (pu) "
             "| peak Vdc (V) | Vdc > 1900 V at (s) | end of run |", "|---|---|---|---|---|---|---|---|---|---|"]
    for m in metrics["runs"]:
        trip = m["protection_trip_time_s"]
        ev = m.get("eprime_vt_frame_excursion_pu")
        lines.append(f"| {m['scenario']} | {m['resistance_pu']:g} | {LABELS.get(m['controller'], m['controller'])} "
                     f"| {m['min_terminal_voltage_pu']:.3f} | {m['eprime_magnitude_excursion_pu']:.3f} "
                     f"| {'-' if ev is None else f'{ev:.3f}'} | {m['eprime_excursion_pu']:.3f} | {m['peak_vdc_v']:.0f} "
                     f"| {'-' if trip is None else f'{trip:.3f}'} | {_end(m)} |")
    return "\n".join(lines)
