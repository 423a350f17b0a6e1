"""Case import and export: MATPOWER files, PYPOWER case dicts, pandapower networks and PSS/E
``.dyr`` dynamic data into the case schema (``envs/cases/README.md``); cases out to pandapower
and PYPOWER for their power flows.

Public API
----------
``import_case(source, *, dyr=None, name=None, f_hz=60.0, ignore_saturation=False,
phase_shift="error") -> Case``
    ``source``: a MATPOWER ``.m`` file (path), a PYPOWER case dict, or a pandapower network.
    ``dyr``: a PSS/E ``.dyr`` file (path) whose records are mapped onto the generators
    (:mod:`envs.io.dyr`). ``f_hz``: the frequency of a MATPOWER or PYPOWER case (a pandapower
    network states its own). The result is validated like a case file; ``case.to_dict()`` is its
    JSON (``torchmpc import FILE [--dyr FILE] --out case.json``).
``parse_matpower(text)``, ``read_matpower(path)``, ``case_dict_from_ppc(ppc, ...)``
    (:mod:`envs.io.matpower`: the mapping table).
``case_dict_from_pandapower(net, ...)``, ``case_to_ppc(case)``, ``to_pandapower(case)``
    (:mod:`envs.io.pandapower_net`).
``parse_dyr(text)``, ``read_dyr(path)``, ``apply_dyr(case_dict, records)``, ``DYR_MODELS``
    (:mod:`envs.io.dyr`: the model table and where the equations differ).
``cli_import(args) -> int``
    ``torchmpc import``.

pandapower and PYPOWER are optional (``pip install 'torchmpc[import]'``): only the pandapower
functions need pandapower; the MATPOWER and ``.dyr`` readers need neither. Errors: what the case
schema cannot represent and malformed input raise :class:`envs.errors.CaseError` (a
``ValueError``) naming the element.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from envs.errors import CaseError
from envs.io.dyr import DYR_MODELS, DyrRecord, apply_dyr, parse_dyr, read_dyr
from envs.io.matpower import case_dict_from_ppc, parse_matpower, read_matpower
from envs.io.pandapower_net import case_dict_from_pandapower, case_to_ppc, to_pandapower

__all__ = ["import_case", "parse_matpower", "read_matpower", "case_dict_from_ppc", "case_dict_from_pandapower",
           "case_to_ppc", "to_pandapower", "parse_dyr", "read_dyr", "apply_dyr", "DyrRecord", "DYR_MODELS",
           "cli_import"]


def import_case(source: Any, *, dyr: "str | Path | None" = None, name: str | None = None, f_hz: float = 60.0,
                ignore_saturation: bool = False, phase_shift: str = "error"):
    """Import a case (see the module docstring) and validate it.

    Parameters
    ----------
    source : str, Path, dict or pandapower network
        A MATPOWER ``.m`` file, a PYPOWER case dict (``baseMVA``, ``bus``, ``gen``, ``branch``),
        or a pandapower network.
    dyr : str or Path, optional
        A PSS/E ``.dyr`` file for the synchronous machines and their controls.
    name : str, optional
        Case name (default: the file's stem, the network's name, or ``"case"``).
    f_hz : float
        System frequency of a MATPOWER/PYPOWER case (default 60).
    ignore_saturation : bool
        Drop GENROU's saturation instead of refusing it.
    phase_shift : str
        pandapower only: ``"error"`` or ``"ignore"`` (:mod:`envs.io.pandapower_net`).

    Returns
    -------
    envs.case.Case

    Raises
    ------
    CaseError
        Unreadable or malformed input, or data the case schema cannot represent.
    TypeError
        ``source`` of an unsupported type.
    """
    from envs.case import case_from_dict

    records = read_dyr(dyr) if dyr is not None else []
    at_mbase = {str(r.bus) for r in records}
    if isinstance(source, (str, Path)):
        path = Path(source)
        if path.suffix.lower() != ".m":
            raise CaseError(f"{path}: expected a MATPOWER case file ending in .m, got {path.suffix or 'no suffix'!r}")
        d = case_dict_from_ppc(read_matpower(path), name=name or path.stem, f_hz=f_hz, source=str(path),
                               rated_at_mbase=at_mbase)
    elif isinstance(source, dict) and "baseMVA" in source:
        d = case_dict_from_ppc(source, name=name or "case", f_hz=f_hz, rated_at_mbase=at_mbase)
    elif hasattr(source, "bus") and hasattr(source, "sn_mva"):
        d = case_dict_from_pandapower(source, name=name, phase_shift=phase_shift, rated_at_mbase=at_mbase)
    else:
        raise TypeError(f"import_case: expected a MATPOWER file path, a PYPOWER case dict or a pandapower "
                        f"network, got {type(source).__name__}")
    if records:
        d = apply_dyr(d, records, ignore_saturation=ignore_saturation)
    return case_from_dict(d)


def cli_import(args) -> int:
    """``torchmpc import FILE [--dyr FILE] [--frequency HZ] [--name NAME] [--ignore-saturation]
    --out case.json``: import a MATPOWER file (with PSS/E dynamic data) and write the case JSON.
    The output path is checked first. Returns 0; 2 with a message on stderr for bad input."""
    import json

    from envs.errors import exit_code
    from envs.paths import check_output_path, write_atomic

    try:
        check_output_path(args.out, "file")
        case = import_case(args.file, dyr=args.dyr, name=args.name, f_hz=args.frequency,
                           ignore_saturation=args.ignore_saturation)
    except (ValueError, LookupError) as exc:
        print(f"torchmpc import: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return exit_code(exc)

    def write(tmp):
        with open(tmp, "w") as fh:
            json.dump(case.to_dict(), fh, indent=1)
            fh.write("\n")
    try:
        write_atomic(args.out, write)
    except OSError as exc:
        print(f"torchmpc import: error: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}: case {case.name!r}, {case.n_bus} buses, {len(case.branches)} branches, "
          f"{case.n_gen} generators, {len(case.static_generators)} static generators, "
          f"s_base {case.s_base:g} MVA, {case.f_hz:g} Hz")
    return 0
