"""Dynamic data from a PSS/E ``.dyr`` file, mapped by model name onto the parameter blocks of the
case schema (``envs/cases/README.md``: ``params``, ``exciter``, ``pss``, ``governor``).

A record is ``IBUS 'MODEL' ID CON(1) ... CON(n) /`` (free format, may span lines, ``/`` ends it;
text after ``/`` on a line and ``//`` comments are skipped). The generator of a record is the
case generator on the bus named ``str(IBUS)`` (the names :mod:`envs.io.matpower` gives). Per unit
on the machine base (the generator's ``mva``), time in seconds, as PSS/E.

============  ================================  ===============================================
PSS/E model   our block                          mapping and where the equations differ
============  ================================  ===============================================
``GENROU``    ``params`` (``model``              T'do T''do T'qo T''qo H D Xd Xq X'd X'q X''d Xl
              ``"subtransient"``,                S(1.0) S(1.2) -> td0p td0pp tq0p tq0pp h d xd
              ``envs.sg``)                       xq xdp xqp xdpp (= xqpp: GENROU has X''q = X''d)
                                                 xl. Equal without saturation: our machine is
                                                 Sauer-Pai's subtransient model (6.110-6.116),
                                                 the same two-axis equations with one d and one q
                                                 damper, written in E'q, psi1d, E'd, psi2q.
                                                 It has no saturation: S(1.0), S(1.2) not 0 is an
                                                 error unless ``ignore_saturation=True`` (then
                                                 dropped). GENROU forms the air-gap torque with
                                                 the speed (Tm = Pm/omega); ours uses power at
                                                 omega = 1 in the swing equation. Ra comes from
                                                 the ``.raw`` ZSORCE in PSS/E: the case's ``ra``
                                                 (SGParams default) is kept.
``GENCLS``    ``params`` (``model``              H D -> h d, and xd = xq = X'd (the case's xdp,
              ``"one-axis"``)                    or the SGParams default; PSS/E takes it from the
                                                 ``.raw`` ZSORCE): the one-axis model with
                                                 Xd = Xq = X'd and a constant field voltage is the
                                                 classical model (constant E' behind X'd).
``SEXS``      ``exciter`` (``envs.sg_controls``) TA/TB TB K TE EMIN EMAX -> ka = K, tr = TE,
                                                 efd_min, efd_max; TA/TB must be 1 (our exciter
                                                 has no lead-lag). Our lag TR filters the
                                                 terminal voltage only and the limits clip the
                                                 output; SEXS's TE lags the whole error (with the
                                                 PSS signal) and limits its state. The response
                                                 to the terminal voltage is the same.
``STAB1``     ``pss``                            K/T T T1/T3 T3 T2/T4 T4 HLIM -> kstab = K/T,
                                                 tw = T, t1 = (T1/T3) T3, t2 = T3,
                                                 t3 = (T2/T4) T4, t4 = T4, vs_max = HLIM: the same
                                                 washout and two lead-lags on the speed deviation.
``TGOV1``     ``governor``                       R T1 VMAX VMIN T2 T3 Dt -> r, tg = T1,
                                                 p_max = VMAX, p_min = VMIN, tt = T3; T2 must be 0
                                                 (our turbine is one lag); Dt (turbine damping
                                                 Dt domega subtracted from Pm) is added to the
                                                 machine's D, which is the same term.
============  ================================  ===============================================

A generator the file describes gets the control its records imply: ``avr-pss`` with an exciter
and a PSS, ``avr`` with an exciter only; without an exciter record it keeps the case's exciter
and control (PSS/E's constant field voltage has no built-in control here: an imported case's
generators have the AVR and PSS at their defaults, :mod:`envs.io.matpower`), and a PSS record
then replaces the case's PSS. So a GENCLS machine is the classical model only where its field
voltage is held (``control: "external"``, ``envs.simulate``); under an AVR it is the one-axis
model with Xd = Xq = X'd. Without a governor record the generator has ``"governor": null``
(constant mechanical power, as PSS/E). A generator the file does not name keeps its case data. An unknown model, a record on a bus without a generator, two machine
ids on one bus, a wrong number of CONs or a parameter outside what the mapping admits is a
:class:`envs.errors.CaseError` naming the record.
"""
from __future__ import annotations

import copy
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from envs.errors import CaseError

__all__ = ["DyrRecord", "parse_dyr", "read_dyr", "apply_dyr", "DYR_MODELS"]


@dataclass(frozen=True)
class DyrRecord:
    """One ``.dyr`` record: bus number, model name (upper case), machine id, CONs, and where it
    starts (``source:line``)."""

    bus: int
    model: str
    machine_id: str
    cons: tuple[float, ...]
    where: str


_MACHINES = {"GENROU": 14, "GENCLS": 2}
_EXCITERS = {"SEXS": 6}
_PSS = {"STAB1": 7}
_GOVERNORS = {"TGOV1": 7}
DYR_MODELS = {**_MACHINES, **_EXCITERS, **_PSS, **_GOVERNORS}
"""The PSS/E models this importer maps, with their number of CONs."""


def parse_dyr(text: str, *, source: str = "dyr text") -> list[DyrRecord]:
    """The records of ``.dyr`` text, in file order (see the module docstring)."""
    records = []
    buf: list[str] = []
    start = 0
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("//", 1)[0]
        while line:
            head, sep, rest = line.partition("/")
            if head.strip():
                if not buf:
                    start = lineno
                buf.append(head)
            if not sep:
                break
            if buf:
                records.append(_record(" ".join(buf), f"{source}:{start}"))
                buf = []
            line = ""  # text after '/' on the same line is a comment in PSS/E
    if buf:
        raise CaseError(f"{source}:{start}: record not terminated by '/'")
    return records


def _record(text: str, where: str) -> DyrRecord:
    try:
        toks = shlex.split(text.replace(",", " "), posix=True)
    except ValueError as exc:
        raise CaseError(f"{where}: cannot read the record ({exc})") from None
    if len(toks) < 3:
        raise CaseError(f"{where}: expected IBUS 'MODEL' ID CON..., got {text.strip()!r}")
    try:
        bus = int(float(toks[0]))
    except ValueError:
        raise CaseError(f"{where}: IBUS: expected a bus number, got {toks[0]!r}") from None
    model = toks[1].upper()
    cons = []
    for t in toks[3:]:
        try:
            cons.append(float(t))
        except ValueError:
            raise CaseError(f"{where}: {model}: expected numeric CONs, got {t!r}") from None
    return DyrRecord(bus, model, toks[2].strip(), tuple(cons), where)


def read_dyr(path: "str | Path") -> list[DyrRecord]:
    """:func:`parse_dyr` of a file; an unreadable file is a :class:`CaseError`."""
    from envs.io.text import read_text

    return parse_dyr(read_text(path, ".dyr file"), source=str(path))


def _cons(r: DyrRecord, names: str) -> dict[str, float]:
    keys = names.split()
    if len(r.cons) != len(keys):
        raise CaseError(f"{r.where}: {r.model}: expected {len(keys)} CONs ({' '.join(keys)}), got {len(r.cons)}")
    return dict(zip(keys, r.cons))


def _machine(r: DyrRecord, block: Mapping[str, Any], ignore_saturation: bool) -> dict:
    if r.model == "GENROU":
        c = _cons(r, "T'do T''do T'qo T''qo H D Xd Xq X'd X'q X''d Xl S(1.0) S(1.2)")
        if (c["S(1.0)"] or c["S(1.2)"]) and not ignore_saturation:
            raise CaseError(f"{r.where}: GENROU at bus {r.bus}: saturation S(1.0) = {c['S(1.0)']:g}, S(1.2) = "
                            f"{c['S(1.2)']:g}: our subtransient machine has none (import with "
                            "ignore_saturation=True / --ignore-saturation to drop it)")
        out = {k: v for k, v in block.items() if str(k).lower() in ("ra", "notes")}
        out.update(model="subtransient", td0p=c["T'do"], td0pp=c["T''do"], tq0p=c["T'qo"], tq0pp=c["T''qo"],
                   h=c["H"], d=c["D"], xd=c["Xd"], xq=c["Xq"], xdp=c["X'd"], xqp=c["X'q"], xdpp=c["X''d"],
                   xqpp=c["X''d"], xl=c["Xl"])
        return out
    c = _cons(r, "H D")  # GENCLS
    from envs.sg import SGParams

    xdp = float(next((v for k, v in block.items() if str(k).lower() == "xdp"), SGParams.xdp))
    return {"model": "one-axis", "h": c["H"], "d": c["D"], "xd": xdp, "xq": xdp, "xdp": xdp}


def _exciter(r: DyrRecord) -> dict:
    c = _cons(r, "TA/TB TB K TE EMIN EMAX")
    if c["TA/TB"] != 1.0:
        raise CaseError(f"{r.where}: SEXS at bus {r.bus}: TA/TB = {c['TA/TB']:g}: our exciter has no lead-lag "
                        "(expected 1)")
    return {"ka": c["K"], "tr": c["TE"], "efd_min": c["EMIN"], "efd_max": c["EMAX"]}


def _pss(r: DyrRecord) -> dict:
    c = _cons(r, "K/T T T1/T3 T3 T2/T4 T4 HLIM")
    return {"kstab": c["K/T"], "tw": c["T"], "t1": c["T1/T3"] * c["T3"], "t2": c["T3"],
            "t3": c["T2/T4"] * c["T4"], "t4": c["T4"], "vs_max": c["HLIM"]}


def _governor(r: DyrRecord) -> tuple[dict, float]:
    c = _cons(r, "R T1 VMAX VMIN T2 T3 Dt")
    if c["T2"] != 0.0:
        raise CaseError(f"{r.where}: TGOV1 at bus {r.bus}: T2 = {c['T2']:g}: our turbine is a single lag "
                        "(expected T2 = 0)")
    return {"r": c["R"], "tg": c["T1"], "tt": c["T3"], "p_max": c["VMAX"], "p_min": c["VMIN"]}, c["Dt"]


def apply_dyr(case: Mapping[str, Any], records: "list[DyrRecord]", *, ignore_saturation: bool = False) -> dict:
    """A copy of case dictionary ``case`` with the dynamic data of ``records`` (:func:`parse_dyr`)
    mapped onto its generators as the module docstring says."""
    d = copy.deepcopy(dict(case))
    gen_on_bus = {str(g.get("bus")): g for g in d.get("generators", [])}
    by_gen: dict[str, dict[str, DyrRecord]] = {}
    ids: dict[str, str] = {}
    for r in records:
        if r.model not in DYR_MODELS:
            raise CaseError(f"{r.where}: unknown PSS/E model {r.model!r} at bus {r.bus} (the models the "
                            f"plant has: {', '.join(sorted(DYR_MODELS))})")
        g = gen_on_bus.get(str(r.bus))
        if g is None:
            raise CaseError(f"{r.where}: {r.model}: bus {r.bus} has no generator in the case (generator "
                            f"buses: {', '.join(sorted(gen_on_bus))})")
        if g.get("kind") != "sg":
            raise CaseError(f"{r.where}: {r.model}: the generator at bus {r.bus} is a {g.get('kind')}, "
                            "these models are a synchronous machine's")
        name = str(g["name"])
        if ids.setdefault(name, r.machine_id) != r.machine_id:
            raise CaseError(f"{r.where}: bus {r.bus}: machine ids {ids[name]!r} and {r.machine_id!r}: the "
                            "case has one generator per bus")
        role = ("machine" if r.model in _MACHINES else "exciter" if r.model in _EXCITERS
                else "pss" if r.model in _PSS else "governor")
        slot = by_gen.setdefault(name, {})
        if role in slot:
            raise CaseError(f"{r.where}: bus {r.bus}: a second {role} model ({r.model}; the first: "
                            f"{slot[role].model} at {slot[role].where})")
        slot[role] = r
    for g in d.get("generators", []):
        slot = by_gen.get(str(g.get("name")))
        if not slot:
            continue
        if "machine" not in slot:
            first = next(iter(slot.values()))
            raise CaseError(f"{first.where}: bus {first.bus}: {first.model} without a machine model "
                            f"(one of {', '.join(sorted(_MACHINES))})")
        g["params"] = _machine(slot["machine"], g.get("params", {}), ignore_saturation)
        if "exciter" in slot:
            g["exciter"] = _exciter(slot["exciter"])
            g["control"] = "avr-pss" if "pss" in slot else "avr"
            g.pop("pss", None)
        if "pss" in slot:
            if g.get("control") not in ("avr-pss", "avr"):
                raise CaseError(f"{slot['pss'].where}: bus {slot['pss'].bus}: a PSS on a generator without "
                                f"an exciter (control {g.get('control', 'external')!r})")
            g["pss"] = _pss(slot["pss"])
            g["control"] = "avr-pss"
        if "governor" in slot:
            g["governor"], dt = _governor(slot["governor"])
            if dt:
                g["params"]["d"] = g["params"].get("d", 0.0) + dt
        else:
            g["governor"] = None
    return d
