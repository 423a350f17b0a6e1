"""``torchmpc reproduce``: run the paper's four Section-4 studies and write ``REPORT.md``.

``torchmpc reproduce [--quick] [--out DIR] [--only eig,mppt,fault,cct,soak]`` runs

=======  ===========================================  ============================================
study    runner                                       paper
=======  ===========================================  ============================================
eig      ``trainers.studies.eig.run_eig``             Fig. 4 (Sec. 4.1): dominant eigenvalues
mppt     ``trainers.studies.mppt.run_mppt``           Table 1 (Sec. 4.2): 600 s MPPT tracking
fault    ``trainers.studies.fault.run_fault``         Figs. 6-7 (Sec. 4.3, Case 1)
cct      ``trainers.studies.cct.run_cct``             Tables 2-3 (Sec. 4.3, Case 2)
soak     ``trainers.studies.soak.run_soak``           not in the paper: every DFIG controller over
                                                      20 seeds of turbulent wind (lock-out check)
=======  ===========================================  ============================================

each into ``DIR/<study>/`` (its ``metrics.json`` and small PNG figures), and writes
``DIR/REPORT.md``: for every study the paper's numbers (``/work/shared/notes/reference-data.md``
section 1, repeated in :data:`PAPER`) beside ours, the figures, and where they differ by how much
and why we think so. The default ``DIR`` is a new folder ``runs/reproduce/<UTC time>``;
``--out runs/reference`` refreshes the committed reference results.

``--quick`` runs a reduced version of every study (short durations, few resistances, a small
bisection budget, few slips) for tests; its report says so in its title and in every section,
and its numbers are not the reference results.

A study that fails or cannot run (a missing runner, an error) does not stop the others: its
section says what happened (the exception's type and message) and the command returns 1.

Each study's folder gets a ``provenance.json`` (time, commit, wall time, quick or not, error).
With ``--only``, the studies not asked for keep the results of an earlier successful invocation
into the same folder (of the same kind, quick or not): the report carries them over and names
their own commit and time, so one study can be re-run without losing the others' sections.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

__all__ = ["PAPER", "STUDIES", "PROVENANCE", "default_out_dir", "run_reproduce", "carried_result", "render_report", "cli_reproduce"]

STUDIES = ("eig", "mppt", "fault", "cct", "soak")

#: the paper's headline numbers (reference-data.md section 1)
PAPER = {
    "eig": {"pi_re_range": (-0.6, -0.5), "pi_zeta_range": (0.08, 0.10),
            "adm": {0.2: (-1.04, 0.1783), -0.2: (-1.44, 0.2698)}, "zeta_m002": {"bdm": 0.2154, "adm": 0.2020}},
    "mppt": {"times": (100, 200, 300, 400, 500, 600),
             "setpoint": (0.2484, 0.4134, 0.5304, 0.5501, 0.8981, 0.2769),
             "adm": (0.2485, 0.4136, 0.5305, 0.5500, 0.8980, 0.2767),
             "bdm": (0.2462, 0.4120, 0.5300, 0.5505, 0.8980, 0.2771)},
    "cct": {("cps", "avr-pss"): 0.6103, ("cps", "bdm"): 0.6502, ("cps", "adm"): 0.6525,
            ("rps", "pi"): 0.6432, ("rps", "bdm"): 0.6651, ("rps", "adm"): 0.6684},
}


# --------------------------------------------------------------------------------------------
# the runners (each returns the study's metrics dict)
# --------------------------------------------------------------------------------------------
def _run_eig(out: Path, quick: bool) -> dict:
    from trainers.studies import eig

    cfg = eig.EigConfig()
    if quick:
        cfg = dataclasses.replace(cfg, slips=(0.1, -0.02), extra_slips=(), settle_time=0.2)
    return eig.run_eig(cfg, out)


def _work_dir(out: Path) -> Path:
    """Where the studies' bulky run folders go (events, checkpoints): beside ``out``, git-ignored
    under ``runs/`` (``runs/reference-work`` for ``runs/reference``), never inside the committed folder."""
    return out.parent.parent / (out.parent.name + "-work")


def _run_mppt(out: Path, quick: bool) -> dict:
    import shutil

    from trainers import experiments as E
    from trainers.studies.mppt import MPPTConfig, run_mppt

    cfg = MPPTConfig()
    work = _work_dir(out)
    run = dataclasses.replace(cfg.run, logdir=str(work), checkpoint_every_s=0.0)
    plant = cfg.plant
    tuning = cfg.tuning
    if quick:
        plant = dataclasses.replace(plant, duration=2.0)
        tuning = dataclasses.replace(tuning, seconds=0.5)
    cfg = dataclasses.replace(cfg, run=run, plant=plant, tuning=tuning)
    records = run_mppt(cfg, E.RunOptions(controllers=("adm", "bdm"), progress=False))
    runs, figures = {}, []
    for rec in records:
        m = dict(rec.metrics)
        m.pop("samples", None)
        m["run_dir"] = str(rec.run_dir)
        runs[rec.controller] = m
        src = Path(rec.run_dir) / "figure.png"
        if src.exists():
            dst = out / f"mppt_{rec.controller}.png"
            shutil.copyfile(src, dst)
            figures.append(dst.name)
    metrics = {"study": "mppt", "quick": quick, "duration_s": cfg.plant.duration,
               "control_dt_s": cfg.plant.control_dt, "runs": runs, "figures": figures}
    from trainers.logger import jsonable

    (out / "metrics.json").write_text(json.dumps(jsonable(metrics), indent=2, sort_keys=True) + "\n")
    return metrics


def _run_fault(out: Path, quick: bool) -> dict:
    from trainers.studies import fault

    return fault.run_fault(fault.quick_config() if quick else fault.FaultConfig(), out)


def _run_cct(out: Path, quick: bool) -> dict:
    from trainers.studies import cct

    return cct.run_cct(cct.quick_config() if quick else cct.CCTConfig(), out)


def _run_soak(out: Path, quick: bool, workers: int = 1) -> dict:
    from trainers.studies import soak

    cfg = soak.quick_config() if quick else soak.SoakConfig()
    return soak.run_soak(dataclasses.replace(cfg, workers=workers), out, work_dir=_work_dir(out) / "soak")


#: ``{study: fn(out, quick) -> metrics}``; each runner also writes its metrics as ``out/metrics.json``
#: (what :func:`carried_result` reads back in a later invocation). ``_run_soak`` also takes
#: ``workers`` (parallel processes; its results do not depend on it), bound by :func:`run_reproduce`.
RUNNERS: dict[str, Callable[[Path, bool], dict]] = {"eig": _run_eig, "mppt": _run_mppt, "fault": _run_fault,
                                                    "cct": _run_cct, "soak": _run_soak}


def validate(out_dir: str | Path, studies=STUDIES) -> Path:
    """The checks of ``torchmpc reproduce`` before any work; writes nothing. Returns ``out_dir`` as a Path.

    Raises
    ------
    trainers.config.ConfigError
        A study name not in :data:`STUDIES` (the nearest and the list).
    trainers.logger.LogDirError
        ``out_dir`` (or, with ``mppt``, its work folder beside it) is a file, under a file or not
        writable.
    """
    from trainers.config import ConfigError
    from trainers.validation import check_output_dir, nearest

    for s in studies:
        if s not in STUDIES:
            raise ConfigError(f"--only: unknown study {s!r}; nearest: {nearest(s, STUDIES)!r}; "
                              f"expected some of {', '.join(STUDIES)}")
    out = check_output_dir(out_dir, "--out")
    if "mppt" in studies or "soak" in studies:
        check_output_dir(_work_dir(out), "the work folder of the mppt and soak runs (beside --out)")
    return out


def run_reproduce(out_dir: str | Path | None = None, *, quick: bool = False, studies=STUDIES,
                  progress: Callable[[str], None] | None = None, runners: dict | None = None,
                  workers: int = 1) -> dict[str, Any]:
    """Run the studies and write ``REPORT.md``; return ``{study: {"metrics", "error", "wall_s"}}``.

    Parameters
    ----------
    out_dir : path, optional
        Output folder (``<out_dir>/<study>/`` per study, ``<out_dir>/REPORT.md``); default
        :func:`default_out_dir`.
    quick : bool
        The reduced version (labelled as such in the report).
    studies : sequence of str
        A subset of :data:`STUDIES` (the report still has every section; those not asked for
        say "not run in this invocation").
    progress : callable, optional
        Called with one-line messages.
    runners : dict, optional
        Replacement runners ``{study: fn(out: Path, quick: bool) -> metrics}`` (tests).
    workers : int
        Parallel processes for the soak study's independent runs.
    """
    out = validate(default_out_dir() if out_dir is None else out_dir, studies)
    out.mkdir(parents=True, exist_ok=True)
    table = dict(RUNNERS, soak=functools.partial(_run_soak, workers=workers), **(runners or {}))
    commit = _git_commit(out)
    results: dict[str, Any] = {}
    for name in STUDIES:
        if name not in studies:
            results[name] = carried_result(out, name, quick)
            continue
        sub = out / name
        sub.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        if progress:
            progress(f"reproduce: {name}{' (quick)' if quick else ''} ...")
        try:
            metrics = table[name](sub, quick)
            err = None
        except Exception as exc:  # one failing study must not hide the others' results
            metrics = None
            err = f"{type(exc).__name__}: {exc}"
            (sub / "error.txt").write_text(traceback.format_exc())
        wall = time.perf_counter() - t0
        results[name] = {"metrics": metrics, "error": err, "wall_s": wall}
        prov = {"generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "commit": commit,
                "wall_s": wall, "quick": bool(quick), "error": err}
        (sub / PROVENANCE).write_text(json.dumps(prov, indent=2, sort_keys=True) + "\n")
        if progress:
            progress(f"reproduce: {name} {'failed: ' + err if err else 'done'} ({wall:.1f} s)")
    report = render_report(results, quick=quick, out_dir=out)
    (out / "REPORT.md").write_text(report)
    return results


PROVENANCE = "provenance.json"
"""Written into each study's folder by :func:`run_reproduce`: when, from which commit, how long,
quick or not, and the error if it failed."""


def carried_result(out: Path, name: str, quick: bool) -> dict:
    """The result of study ``name`` from an earlier invocation into the same ``out`` folder: its
    ``metrics.json`` with the ``provenance.json`` written beside it, if both exist, that run
    succeeded and it was of the same kind (``quick`` or not). Otherwise a result that says the
    study was not run in this invocation. A carried result keeps its own commit and time
    (``"carried"``), which the report prints in its section and in the status table."""
    sub = out / name
    try:
        prov = json.loads((sub / PROVENANCE).read_text())
        metrics = json.loads((sub / "metrics.json").read_text())
    except (OSError, ValueError):
        prov = metrics = None
    if not isinstance(prov, dict) or prov.get("error") or bool(prov.get("quick")) != bool(quick) \
            or not isinstance(metrics, dict):
        return {"metrics": None, "error": "not run in this invocation", "wall_s": 0.0}
    return {"metrics": metrics, "error": None, "wall_s": float(prov.get("wall_s") or 0.0), "carried": prov}


def _carried_note(res: dict) -> str:
    c = res.get("carried")
    return f"carried over from the invocation at {c.get('generated')} (commit {c.get('commit')})" if c else ""


# --------------------------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------------------------
def _git_commit(out_dir: Path | None = None) -> str:
    """``abc1234`` or ``abc1234 + uncommitted changes in N tracked files`` (``unknown`` without git).

    Files under ``out_dir`` (the report's own outputs, rewritten by this run) are not counted.
    """
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=here, timeout=10).stdout.strip() or "unknown"
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                             cwd=here, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=here, timeout=10).stdout.splitlines()
    except Exception:  # no git: the report still renders
        return "unknown"
    if out_dir is not None and top:
        try:
            prefix = Path(out_dir).resolve().relative_to(Path(top).resolve()).as_posix().rstrip("/") + "/"
        except ValueError:  # the outputs are outside the repository
            prefix = None
        if prefix:
            dirty = [line for line in dirty if not line[3:].strip('"').startswith(prefix)]
    return f"`{head}`" + (f" + uncommitted changes in {len(dirty)} tracked files" if dirty else "")


def _sci(v) -> str:
    """Three significant digits (small tracking errors must not print as 0.000)."""
    return "-" if v is None else f"{float(v):.3g}"


def _fmt(v, nd=4):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _figs(metrics: dict | None, study: str, out_dir: Path) -> list[str]:
    if not metrics:
        return []
    names = metrics.get("figures") or sorted(p.name for p in (out_dir / study).glob("*.png"))
    lines = []
    for n in names:
        p = Path(n)
        rel = p if p.is_absolute() else Path(study) / p
        lines.append(f"![{p.stem}]({rel.as_posix()})")
    return lines


def _section_header(name: str, title: str, res: dict, quick: bool) -> list[str]:
    lines = [f"## {title}", ""]
    if quick:
        lines += ["**QUICK RUN: reduced study, not the reference numbers.**", ""]
    if res["error"]:
        lines += [f"Not available: {res['error']}", ""]
    else:
        note = _carried_note(res)
        lines += [f"Wall time {res['wall_s']:.1f} s; metrics in `{name}/metrics.json`"
                  + (f"; {note}." if note else "."), ""]
    return lines


def _eig_section(res: dict, quick: bool, out_dir: Path) -> list[str]:
    lines = _section_header("eig", "1. eig: dominant eigenvalues over slip (paper Fig. 4)", res, quick)
    p = PAPER["eig"]
    lines += ["Paper (Sec. 4.1 text): with the rotor-side PI the dominant eigenvalues have real parts "
              f"{p['pi_re_range'][0]} to {p['pi_re_range'][1]} 1/s, damping {p['pi_zeta_range'][0]}-"
              f"{p['pi_zeta_range'][1]}; ADM-MPC at S = 0.2: real part -1.04, damping 0.1783; at S = -0.2: "
              "-1.44, 0.2698; at S = -0.02 (off the bank) damping BDM-MPC 0.2154, ADM-MPC 0.2020.", ""]
    m = res["metrics"]
    table_md = out_dir / "eig" / "eig_table.md"
    if m and table_md.exists():
        # the study's own tables (written by trainers.studies.eig), headings moved one level down
        body = table_md.read_text().splitlines()
        body = [("#" + ln if ln.startswith("## ") else ln) for ln in body if not ln.startswith("# ")]
        lines += ["Ours (from `eig/eig_table.md`, written by the eig study):", ""] + body + [""]
        lines += _figs(m, "eig", out_dir) + [""]
    elif m:
        rows = _eig_rows(m)
        if rows:
            lines += ["| controller | slip | dominant eigenvalue (1/s) | damping ratio | paper |", "|---|---|---|---|---|"]
            lines += rows + [""]
        else:
            lines += ["(the eig metrics have no per-controller, per-slip table this report can read; see "
                      "`eig/metrics.json`)", ""]
        lines += _figs(m, "eig", out_dir) + [""]
    lines += _eig_mode_reading(m)
    lines += ["Where ours differ and why: see `trainers/studies/eig.md` (the study's own write-up). In short, our "
              "`rps` is a reconstruction of the paper's missing Fig. 3; its dominant mode with PI is the SG1-SG2 "
              "swing, damped by the machines' damper windings and PSS well above the paper's 0.08-0.10 (the "
              "table), and the DFIG's controller does not move it: the same mode with the rotor voltage held at "
              "its operating value (no rotor-side control at all) has the same eigenvalue where that system is "
              "stable, and its top participations are the two SG speeds, not the farm's states.", ""]
    return lines


def _eig_mode_reading(m: dict | None) -> list[str]:
    """Generated from the metrics: whether the DFIG controller moves the dominant mode, with the
    numbers (the PI's dominant mode, the MPCs' change of it, the farm's participation in it)."""
    try:
        rows = [e for e in (m or {}).get("per_slip") or [] if e.get("pi", {}).get("dominant")]
        if not rows:
            return []
        pi = [e["pi"]["dominant"] for e in rows]
        z = [d["damping"] for d in pi]
        part = max(d.get("dfig_participation", 0.0) for d in pi)
        same, other = [], []
        for e in rows:
            lam_pi = complex(*e["pi"]["dominant"]["eigenvalue"])
            for k in ("bdm", "adm"):
                d = (e.get(k) or {}).get("dominant")
                if not d:
                    continue
                if d.get("controller_participation", 0.0) > 0.1:
                    other.append(f"{k.upper()}-MPC at S = {e['slip']:+.2f} ({d['frequency_hz']:.2f} Hz, damping "
                                 f"{d['damping']:.3f})")
                else:
                    same.append(abs(complex(*d["eigenvalue"]) - lam_pi))
        text = (f"Does the DFIG controller move the dominant mode? With the PI the dominant mode is the SG1-SG2 "
                f"swing at every one of the {len(rows)} slips (damping {min(z):.3f}-{max(z):.3f}); the farm's "
                f"states take at most {part:.1e} of its participation, so no rotor-side controller can move it")
        if same:
            text += (f": with BDM-MPC or ADM-MPC in place of the PI it moves by at most {max(same):.2g} 1/s")
        text += "."
        if other:
            text += (" Where an MPC's least-damped mode in the band is one of its own (controller participation "
                     "above 0.1), it is listed: " + "; ".join(other) + ".")
        return [text, ""]
    except Exception:  # a reading must never break the report
        return []


def _eig_rows(m: dict) -> list[str]:
    """Rows from the eig metrics: ``metrics['results'][controller][slip]`` or a list of records."""
    from trainers.studies.fault import LABELS

    p = PAPER["eig"]
    rows = []
    table = m.get("table") or m.get("results") or m.get("by_controller")
    if isinstance(table, dict):
        for kind, by_slip in table.items():
            if not isinstance(by_slip, dict):
                continue
            for slip, rec in by_slip.items():
                if not isinstance(rec, dict):
                    continue
                ev = rec.get("dominant_eigenvalue") or rec.get("eigenvalue")
                z = rec.get("damping_ratio") or rec.get("damping") or rec.get("zeta")
                try:
                    s = float(slip)
                except (TypeError, ValueError):
                    continue
                paper = "-"
                if kind == "adm" and round(s, 4) in p["adm"]:
                    paper = f"{p['adm'][round(s, 4)][0]} / {p['adm'][round(s, 4)][1]}"
                elif abs(s + 0.02) < 1e-9 and kind in p["zeta_m002"]:
                    paper = f"damping {p['zeta_m002'][kind]}"
                elif kind == "pi":
                    paper = "re -0.5..-0.6, damping 0.08-0.10"
                evs = (f"{ev[0]:.3f} {'+' if ev[1] >= 0 else '-'} j{abs(ev[1]):.3f}"
                       if isinstance(ev, (list, tuple)) and len(ev) == 2 else _fmt(ev))
                rows.append(f"| {LABELS.get(kind, kind)} | {s:g} | {evs} | {_fmt(z)} | {paper} |")
    return rows


def _mppt_section(res: dict, quick: bool, out_dir: Path) -> list[str]:
    from trainers.registry import controller

    lines = _section_header("mppt", "2. mppt: MPPT tracking under the paper's wind profile (paper Table 1)", res, quick)
    p = PAPER["mppt"]
    lines += ["Paper Table 1 (active power, pu):", "",
              "| t (s) | " + " | ".join(str(t) for t in p["times"]) + " |",
              "|---|" + "---|" * len(p["times"]),
              "| set point | " + " | ".join(f"{v:.4f}" for v in p["setpoint"]) + " |",
              *(f"| {controller(k).label} | " + " | ".join(f"{v:.4f}" for v in p[k]) + " |" for k in ("adm", "bdm")),
              ""]
    m = res["metrics"]
    if m:
        runs = m.get("runs", {})
        kinds = [k for k in ("adm", "bdm") if k in runs]
        if kinds:
            rows = {k: {int(r["t"]): r for r in runs[k].get("table1", [])} for k in kinds}
            ts = [t for t in p["times"] if any(t in rows[k] for k in kinds)]
            reached = ", ".join(f"{controller(k).label} {_fmt(runs[k].get('duration_s'), 1)} s"
                                + (f" ({runs[k]['reason'].split(':')[0]})" if runs[k].get("reason") else "")
                                for k in kinds)
            lines += [f"Ours ({m.get('duration_s')} s requested; simulated: {reached}; control sample "
                      f"{m.get('control_dt_s')} s; P = Ps + Pr, pu on the machine base, at the first control sample "
                      "at or after each time; a time the run did not reach is absent):", "",
                      "| t (s) | " + " | ".join(str(t) for t in ts) + " |", "|---|" + "---|" * len(ts)]
            first = rows[kinds[0]]
            lines.append("| Pref (plant MPPT) | " + " | ".join(f"{first[t]['pref']:.4f}" if t in first else "-"
                                                          for t in ts) + " |")
            for k in kinds:
                lab = controller(k).label
                lines.append(f"| {lab} | " + " | ".join(f"{rows[k][t]['p_total']:.4f}" if t in rows[k] else "-"
                                                        for t in ts) + " |")
            for k in kinds:
                lab = controller(k).label
                errs = [abs(rows[k][t]["p_err"]) for t in ts if t in rows[k]]
                pe = [abs(a - b) for a, b in zip(p["adm" if k == "adm" else "bdm"], p["setpoint"])]
                lines.append("")
                lines.append(f"- {lab}: max |Pref - P| at the sample times "
                             f"{(f'{max(errs):.2e}' if errs else '- (no sample time reached)')} pu (paper: "
                             f"{max(pe):.1e} pu); whole-run RMS tracking error of Ps {_sci(runs[k].get('p_rmse'))} "
                             f"pu, max {_sci(runs[k].get('p_max_abs_err'))} pu; Vdc {_fmt(runs[k].get('vdc_min_v'), 1)}"
                             f"-{_fmt(runs[k].get('vdc_max_v'), 1)} V; wall {_fmt(runs[k].get('wall_s'), 1)} s, "
                             f"{_fmt(runs[k].get('real_time_factor'), 1)}x real time"
                             + (f"; ended: {runs[k]['reason']}" if runs[k].get("reason") else "") + ".")
            lines.append("")
        lines += _figs(m, "mppt", out_dir) + [""]
    if m:
        short = [f"{controller(k).label} stopped at {r.get('duration_s', 0):.1f} s "
                 f"({(r.get('reason') or '').split(':')[0]})"
                 for k, r in (m.get("runs") or {}).items()
                 if r.get("duration_s") is not None and m.get("duration_s") and r["duration_s"] < m["duration_s"] - 1e-6]
        if short:
            lines += [f"**The runs did not reach {m.get('duration_s')} s**: " + "; ".join(short) + ". The Table 1 "
                      "columns after that are missing. This is the trainer's closed loop as it stands at the commit "
                      "above (the project README's \"Running experiments\" section documents the first-ramp "
                      "collapse and what was tried); nothing here was changed to avoid it.", ""]
    lines += ["Where ours differ and why: our wind profile (`envs.wind.paper_wind_profile`) is built so that the "
              "plant's MPPT set point equals Table 1's on each plateau at steady state; at the sample times, 75 s "
              "after a ramp, the rotor speed (slow MPPT mode) has not fully settled, so `Pref` is up to 0.01 pu "
              "below the paper's set point (the row above); the controllers' rows are what the closed loop gave. The experiment's choices (10 ms control sample, "
              "rate tuning) are documented in `trainers/studies/mppt.py`.", ""]
    return lines


def _fault_section(res: dict, quick: bool, out_dir: Path) -> list[str]:
    from trainers.studies import fault as F

    lines = _section_header("fault", "3. fault: mid-line three-phase faults (paper Figs. 6-7)", res, quick)
    lines += ["Paper (Sec. 4.3, Case 1; Figs. 6-7 are missing from our copy, only their captions and the text "
              "remain): faults in the middle of L3-1 (S = 0.1) and L1-1 (S = -0.02), cleared after 0.1 s, fault "
              "resistance decreased step by step; ADM-MPC gives the smallest E' oscillation and terminal-voltage "
              "drop, then BDM-MPC, then PI; lower DC-link voltage with ADM-MPC. No numbers are printed.", ""]
    m = res["metrics"]
    if m:
        lines += [F.markdown_table(m), ""]
        if m.get("not_run"):
            lines += ["Not run: " + "; ".join(f"{k}: {v}" for k, v in m["not_run"].items()), ""]
        if m.get("failed"):
            lines += ["Runs that failed (no metrics): " + "; ".join(
                f"{f['scenario']} {f['controller']} R={f['resistance_pu']:g}: {f['error'][:200]}" for f in m["failed"]), ""]
        lines += _fault_ranking(m)
        lines += _figs(m, "fault", out_dir) + [""]
    lines += ["Where ours differ and why: `trainers/studies/fault.md` (results and hypotheses; nothing tuned). "
              "Choices (fault resistance steps, fault at t = 0.1 s instead of 0+, protection not acted on, wind "
              "held, 1 ms control sample) are documented there too.", ""]
    return lines


def _fault_ranking(m: dict) -> list[str]:
    """Per scenario and resistance: which controller had the smallest dip / excursion / Vdc peak."""
    from trainers.studies.fault import LABELS

    out = []
    n_cmp = n_adm = n_pi = 0
    for scen, by_ctrl in m.get("table", {}).items():
        if len(by_ctrl) < 2:
            continue
        rs = sorted({r for d in by_ctrl.values() for r in d}, key=float, reverse=True)
        for key, better, lab in (("min_terminal_voltage_pu", max, "highest minimum Vt"),
                                 ("eprime_magnitude_excursion_pu", min, "smallest |E'| excursion"),
                                 ("eprime_vt_frame_excursion_pu", min, "smallest excursion of E' in the V_T frame"),
                                 ("peak_vdc_v", min, "lowest peak Vdc")):
            wins = []
            for r in rs:
                cand = {k: d[r][key] for k, d in by_ctrl.items()
                        if r in d and d[r].get("completed", True) and d[r].get(key) is not None}
                if cand:
                    best = better(cand, key=cand.get)
                    wins.append(f"R={r}: {LABELS.get(best, '?')}")
                    n_cmp += 1
                    n_adm += best == "adm"
                    n_pi += best == "pi"
            out.append(f"- {scen}, {lab}: " + ", ".join(wins))
    if not out:
        return []
    head = [f"Best controller per scenario, resistance and metric, among the runs that completed (a run that "
            f"stopped at a DC-link collapse is excluded): ADM-MPC best in {n_adm} of {n_cmp} comparisons, PI in "
            f"{n_pi}. The paper's claim is ADM-MPC best throughout.", ""]
    return head + out + [""]


def _cct_section(res: dict, quick: bool, out_dir: Path) -> list[str]:
    from trainers.studies import cct as C

    lines = _section_header("cct", "4. cct: critical clearing time, bolted fault at B3-1 (paper Tables 2-3)", res, quick)
    lines += ["Paper: CPS (farm replaced by an SG equal to SG2) AVR+PSS 0.6103 s, BDM-MPC 0.6502 s, ADM-MPC "
              "0.6525 s; RPS PI 0.6432 s, BDM-MPC 0.6651 s, ADM-MPC 0.6684 s (increase relative to CPS AVR+PSS: "
              "0, 6.54, 6.91, 5.39, 8.98, 9.52 %).", ""]
    m = res["metrics"]
    if m:
        lines += [C.markdown_table(m), ""]
        if m.get("not_run"):
            lines += ["Not run: " + "; ".join(f"{k}: {v}" for k, v in m["not_run"].items()), ""]
        cfg = m.get("config", {})
        lines += [f"Bracket {cfg.get('lower')}-{cfg.get('upper')} s, tolerance {cfg.get('tol')} s, "
                  f"evaluation budget {cfg.get('max_evaluations') or 'none'}, post-fault window "
                  f"{cfg.get('post_fault_window')} s, MPC control interval {cfg.get('control_dt')} s.", ""]
        lines += _figs(m, "cct", out_dir) + [""]
    lines += ["Where ours differ and why (`trainers/studies/cct.md` has the details): the CPS CCT depends strongly on "
              "SG3's pre-fault loading, which the paper does not give (the sensitivity row moves SG3 from our 354 MW "
              "to SG2's 700 MW); in `rps` the two machines sit on one side of the L3 corridor, swing together and "
              "cannot lose synchronism within the bracket. The readings `rps-sg2w` (SG2 on the wind side of the "
              "corridor) and `rps-t1-sg2w` (also the paper's T1 as printed and the 7-turbine farm it can carry; "
              "`envs/cases/README.md`) can; `cps-sg2w` is the conventional system with the same placement. A row "
              "whose limiting mechanism is the DC link is the clearing time at which the farm's DC link collapses "
              "in a longer fault (the converter model's validity stop), not a loss of synchronism; an MPC row "
              "missing from the table is listed under 'Not run' with the error it raised. Criterion, window, "
              "bracket: `trainers/studies/cct.md`.", ""]
    return lines


def _soak_section(res: dict, quick: bool, out_dir: Path) -> list[str]:
    from trainers.studies import soak as S

    lines = _section_header("soak", "5. soak: every DFIG controller under turbulent wind (not in the paper)",
                            res, quick)
    lines += ["The paper runs one deterministic wind profile (Table 1). This study runs each DFIG controller on "
              "many seeds of turbulent wind (`trainers/studies/soak.py`): ADM-MPC with the trainer's default bound "
              "on the network's outputs, and with the paper's literal rule (no bound), whose weights lock onto "
              "one model (`trainers/studies/lockout.md`). The bound was chosen on seeds 0-9; these seeds were "
              "not used for it.", ""]
    m = res["metrics"]
    if m:
        lines += [f"{len(m['seeds'])} seeds ({m['seeds'][0]}-{m['seeds'][-1]}) x {m['duration_s']:g} s, control "
                  f"interval {m['control_dt_s']} s, case `{m['case']}`; ADM learning rates (tuned once per "
                  "variant by the mppt procedure): " + ", ".join(f"{k} {v:.3g}" for k, v in m["eta"].items())
                  + ".", "", S.markdown_table(m), ""]
        lines += _figs(m, "soak", out_dir) + [""]
    return lines


def _summary(results: dict) -> list[str]:
    """Headline comparisons, generated from the metrics (never typed in)."""
    from trainers.studies.fault import LABELS

    out = []
    try:
        m = results.get("eig", {}).get("metrics") or {}
        res = m.get("results") or {}
        parts = []
        for k in ("pi", "bdm", "adm"):
            z = [v.get("damping") for v in (res.get(k) or {}).values() if isinstance(v, dict) and v.get("damping") is not None]
            if z:
                parts.append(f"{LABELS[k]} {min(z):.3f}-{max(z):.3f}")
        if parts:
            out.append("- **eig**: damping ratio of the dominant mode over the slips: " + ", ".join(parts)
                       + " (paper: PI 0.08-0.10; ADM-MPC 0.1783 at S = 0.2, 0.2698 at S = -0.2).")
    except Exception:  # a summary line must never break the report
        pass
    try:
        m = results.get("mppt", {}).get("metrics") or {}
        parts = []
        for k, r in (m.get("runs") or {}).items():
            end = f"ended at {r.get('duration_s', 0):.1f} s: {r['reason'].split(':')[0]}" if r.get("reason") else \
                f"completed {r.get('duration_s', 0):.0f} s"
            parts.append(f"{LABELS.get(k, k)} {end}, RMS Ps error {_sci(r.get('p_rmse'))} pu")
        if parts:
            out.append(f"- **mppt** ({m.get('duration_s')} s requested): " + "; ".join(parts) + ".")
    except Exception:
        pass
    try:
        m = results.get("fault", {}).get("metrics") or {}
        rows = _fault_ranking(m)
        if rows:
            out.append("- **fault**: " + rows[0])
    except Exception:
        pass
    try:
        m = results.get("cct", {}).get("metrics") or {}
        parts = []
        for r in m.get("results") or []:
            mech = r.get("limiting_mechanism")
            val = (f"{r['cct_s']:.4f} s" if r["status"] == "ok" else r["describe"])
            if mech == "loss of synchronism":
                tag = ""
            elif mech is None and r["status"] != "ok":
                tag = " (stable over the whole bracket: no CCT)"
            else:
                tag = f" ({mech or 'unknown limit'}, not comparable)"
            var = f", {r['variant']}" if r.get("variant") else ""
            parts.append(f"{r['case'].upper()} {LABELS.get(r['controller'], r['controller'])}{var} {val}{tag} "
                         f"[paper {r['paper_cct_s']}]")
        for k, v in (m.get("not_run") or {}).items():
            parts.append(f"{k}: not obtained ({v.split(':')[0] if v.startswith('failed') else 'not run'}"
                         f"{': ' + v.split(':')[1].strip() if v.startswith('failed') else ''})")
        if parts:
            out.append("- **cct**: " + "; ".join(parts) + ".")
    except Exception:
        pass
    try:
        from trainers.studies.soak import LABELS as SOAK_LABELS

        m = results.get("soak", {}).get("metrics") or {}
        parts = [f"{SOAK_LABELS.get(k, k)} {s['completed']}/{s['runs']} completed, median RMS P error "
                 f"{_sci(s['p_rmse_median'])} pu" for k, s in (m.get("summary") or {}).items()]
        if parts:
            out.append(f"- **soak** ({len(m['seeds'])} seeds x {m['duration_s']:g} s of turbulent wind): "
                       + "; ".join(parts) + ".")
    except Exception:
        pass
    return (["## Summary", ""] + out + [""]) if out else []


def render_report(results: dict, *, quick: bool, out_dir: Path, notes: str | None = None) -> str:
    """The markdown of ``REPORT.md`` from the per-study results of :func:`run_reproduce`."""
    title = "# Reproduction report" + (" -- QUICK RUN (reduced studies, NOT the reference results)" if quick else "")
    total = sum(r["wall_s"] for r in results.values() if not r.get("carried"))
    carried = [n for n in STUDIES if results.get(n, {}).get("carried")]
    lines = [title, "",
             f"Generated by `torchmpc reproduce{' --quick' if quick else ''}` at "
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} from commit {_git_commit(out_dir)}; "
             f"wall time of this invocation {total:.0f} s on this machine."
             + (f" Carried over from earlier invocations into the same folder, each with its own commit "
                f"and time (table below): {', '.join(carried)}." if carried else ""), "",
             "Paper: X.-M. Li et al., \"Adaptive Multiple MPC for a Wind Farm with DFIG: a Decentralized-"
             "Coordinated Approach\", J. Electr. Eng. Technol., 2016; its numbers are quoted from the text "
             "(its figures are missing from our copy). Our plant is a reconstruction (`envs/cases/README.md`): "
             "differences in the system explain most differences in the numbers; nothing was tuned to match.", "",
             "Test bench of these results: the synchronous machines with damper windings (subtransient, "
             "`envs/components.md` section 2), every DFIG's fault ride-through in force in every study (crowbar, "
             "DC chopper, converter current limits, rotor voltage limited by Vdc; section 9), and every DFIG "
             "controller tuned to the PI's power-loop rise time with the PI's Ps reference "
             "(`trainers/tuning.md`).", "",
             "| study | status | wall (s) |", "|---|---|---|"]
    for name in STUDIES:
        r = results.get(name, {"error": "not run", "wall_s": 0.0})
        status = r["error"].splitlines()[0][:120] if r.get("error") else "ok"
        if r.get("carried"):
            status += f" ({_carried_note(r)})"
        lines.append(f"| {name} | {status} | {r.get('wall_s', 0.0):.1f} |")
    lines.append("")
    lines += _summary(results)
    if notes:
        lines += [notes, ""]
    empty = {"metrics": None, "error": "not run", "wall_s": 0.0}
    lines += _eig_section(results.get("eig", empty), quick, out_dir)
    lines += _mppt_section(results.get("mppt", empty), quick, out_dir)
    lines += _fault_section(results.get("fault", empty), quick, out_dir)
    lines += _cct_section(results.get("cct", empty), quick, out_dir)
    lines += _soak_section(results.get("soak", empty), quick, out_dir)
    return "\n".join(lines) + "\n"


def default_out_dir() -> Path:
    """``runs/reproduce/<UTC time>``: the default ``--out`` of ``torchmpc reproduce``, a new folder,
    so that the committed ``runs/reference`` changes only when asked (``--out runs/reference``)."""
    return Path("runs") / "reproduce" / time.strftime("%Y%m%d-%H%M%S", time.gmtime())


def cli_reproduce(args) -> int:
    """``torchmpc reproduce``: 0 if every requested study ran, 1 otherwise (the report is written
    anyway), 2 on bad input before any work (:func:`validate`, ``--threads`` or ``--workers`` below 1)."""
    only = getattr(args, "only", None)
    studies = tuple(s.strip() for s in only.split(",")) if only else STUDIES
    threads = getattr(args, "threads", 1)
    workers = getattr(args, "workers", 1)
    out = getattr(args, "out", None) or default_out_dir()
    try:
        validate(out, studies)
        from trainers.config import ConfigError

        if threads is None or threads < 1:
            raise ConfigError(f"--threads: expected a positive number of threads, got {threads!r}")
        if workers is None or workers < 1:
            raise ConfigError(f"--workers: expected a positive number of processes, got {workers!r}")
    except (ValueError, OSError) as exc:
        print(f"torchmpc reproduce: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    try:
        import torch

        # one intra-op thread: the controller's small matrices gain nothing from more, and on a
        # shared 2-core machine two threads made a 1 s closed-loop run 4x slower (1.5 s vs 6.5 s)
        torch.set_num_threads(max(1, threads))
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    print(f"torchmpc reproduce: writing into {out}", flush=True)
    results = run_reproduce(out, quick=bool(getattr(args, "quick", False)), studies=studies,
                            progress=lambda s: print(s, flush=True), workers=workers)
    out = Path(out)
    print(f"wrote {out / 'REPORT.md'}{' (QUICK: reduced studies)' if getattr(args, 'quick', False) else ''}")
    failed = [k for k in studies if results[k]["error"]]
    if failed:
        print(f"studies that did not run: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0
