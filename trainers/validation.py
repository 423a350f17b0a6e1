"""Input checks of the experiments, run before any work.

Every experiment registers a ``validate(cfg, opts) -> cfg`` beside its ``run_fn``
(``trainers.experiments.register``). The command line calls it before the run (a failure exits
2) and the run function calls it first, so the Python API gets the same checks. A validation
reads (the case, a resume folder) and writes nothing: a run that fails it leaves no folder. It
returns the configuration the run uses (e.g. with ``--controller`` applied).

The checkers here are shared by the experiments' validations; each error is typed, names the
configuration key, what was expected and what came, and for a name the nearest known one:

=====================  ==================================================================
error                  raised for
=====================  ==================================================================
``ConfigError``        a value of the wrong type, NaN or infinite, out of its range
``ControllerError``    an unknown controller name, a controller that does not fit the case
``UnknownNameError``   an unknown case, generator, line or bus name
``CaseError``          a malformed case file
``LogDirError``        an output folder that is a file, under a file, or not writable
``CheckpointError``    a resume folder that does not exist or holds no run
=====================  ==================================================================
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

from .config import ConfigError

__all__ = ["nearest", "check_choice", "check_case", "check_name", "expand_controllers", "check_number", "check_slip",
           "check_settings", "check_output_dir", "check_study_output", "check_resume_folder"]


def nearest(name: Any, known: Iterable[str]) -> Optional[str]:
    """The known name closest to ``name`` however far (``envs.case.nearest_name`` without a
    similarity cutoff), None only if ``known`` is empty."""
    from envs.case import nearest_name

    return nearest_name(name, known, cutoff=0.0)


def _unknown(what: str, name: Any, known: Sequence[str], key: str) -> str:
    near = nearest(name, known)
    hint = f"; nearest: {near!r}" if near is not None else ""
    return f"{key}: unknown {what} {name!r}{hint}; known: {', '.join(map(str, known))}"


def check_name(what: str, name: Any, known: Sequence[str], key: str) -> str:
    """``name`` if it is one of ``known``, else :class:`envs.errors.UnknownNameError` naming the nearest."""
    from envs.errors import UnknownNameError

    if name not in known:
        raise UnknownNameError(_unknown(what, name, list(known), key))
    return name


def check_choice(value: Any, choices: Sequence[Any], key: str) -> Any:
    """``value`` if it is one of ``choices`` (an option of the configuration), else
    :class:`ConfigError` naming the nearest."""
    if value not in choices:
        raise ConfigError(_unknown("value", value, list(choices), key))
    return value


def check_case(case: Any, key: str = "case"):
    """The loaded and validated case (``envs.case.load_case``).

    Raises
    ------
    UnknownNameError
        Unknown built-in name (the nearest built-in and the list).
    CaseError
        A malformed or unreadable case file (prefixed with ``key``).
    """
    from envs.case import Case, list_cases, load_case
    from envs.errors import CaseError, UnknownNameError

    if isinstance(case, Case):
        return case
    try:
        return load_case(case)
    except UnknownNameError:
        raise UnknownNameError(_unknown("case", case, list(list_cases()), key)) from None
    except CaseError as exc:
        raise CaseError(f"{key}: {exc}") from None


def expand_controllers(requested: Sequence[str], *, default: Sequence[str], every: Sequence[str],
                       allowed: Optional[Sequence[str]] = None, key: str = "--controller") -> tuple:
    """``--controller`` values as a tuple of kinds, in order, without repeats (``all`` = ``every``;
    nothing requested = ``default``).

    Raises
    ------
    ControllerError
        A name neither ``all`` nor in ``allowed`` (default ``every``): the nearest and the list.
    """
    from .controller_factory import ControllerError

    allowed = tuple(every if allowed is None else allowed)
    out: list = []
    for c in tuple(requested or ()) or tuple(default):
        if c != "all" and c not in allowed:
            raise ControllerError(_unknown("controller", c, allowed, key) + ", all")
        for k in (every if c == "all" else (c,)):
            if k not in out:
                out.append(k)
    if not out:
        raise ControllerError(f"{key}: expected at least one controller of {', '.join(allowed)}, got none")
    return tuple(out)


def check_number(value: Any, key: str, *, minimum: float = -math.inf, maximum: float = math.inf,
                 low_open: bool = False, high_open: bool = False, none: bool = False,
                 integer: bool = False) -> Any:
    """``value`` if it is a finite number within the bounds (open or closed), else :class:`ConfigError`.

    ``none``: None is accepted too. ``integer``: an int is expected. An infinite bound accepts
    an infinite value only where the configuration type admits it (``trainers.config.FloatOrInf``).
    """
    if value is None and none:
        return value
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type or math.isnan(value):
        raise ConfigError(f"{key}: expected {'an integer' if integer else 'a number'}"
                          f"{' or null' if none else ''}, got {value!r}")
    lo_ok = value > minimum if low_open else value >= minimum
    hi_ok = value < maximum if high_open else value <= maximum
    if not (lo_ok and hi_ok):
        lo = "(" if low_open else "["
        hi = ")" if high_open else "]"
        raise ConfigError(f"{key}: expected a value in {lo}{minimum:g}, {maximum:g}{hi}, got {value!r}")
    return value


def check_slip(value: Any, key: str) -> float:
    """A DFIG operating slip ``S = 1 - omega_r`` on the MPPT characteristic (``envs.turbine.wind_for_slip``
    says where it is defined: S in (-0.21, 0.3)); else :class:`ConfigError`."""
    from envs.turbine import wind_for_slip

    check_number(value, key, minimum=-1.0, maximum=1.0, low_open=True, high_open=True)
    try:
        wind_for_slip(value)
    except ValueError as exc:
        raise ConfigError(f"{key}: {exc}") from None
    return float(value)


def check_settings(settings, case, key: str, kinds: Sequence[str] = ()) -> None:
    """The ranges and names of a ``ControllerSettings`` for ``case``; ``kinds`` are the controllers
    the run builds (each must fit the case: ``trainers.controller_factory.external_generators``)."""
    import dataclasses

    from .controller_factory import external_generators

    from torchmpc.learning import GRADIENT_PATHS

    check_choice(settings.path, GRADIENT_PATHS, f"{key}.path")
    if settings.prior_width != "auto":
        check_number(settings.prior_width, f"{key}.prior_width", minimum=0.0, low_open=True, none=True)
    check_number(settings.eta, f"{key}.eta", minimum=0.0, low_open=True, none=True)
    check_number(settings.alpha, f"{key}.alpha", minimum=0.0, maximum=1.0, high_open=True)
    for name in ("Np", "Nu", "n_hidden"):
        check_number(getattr(settings, name), f"{key}.{name}", minimum=1, integer=True)
    for name in ("grad_limit", "q_machine", "q_disturbance", "r_noise", "warm_start_s", "bayes_delta"):
        check_number(getattr(settings, name), f"{key}.{name}", minimum=0.0)
    check_number(settings.bayes_K, f"{key}.bayes_K", minimum=0.0, low_open=True, none=True)
    for name in ("W_y", "W_u", "W_x"):
        for i, w in enumerate(() if getattr(settings, name) == "matched" else getattr(settings, name)):
            check_number(w, f"{key}.{name}[{i}]", minimum=0.0)
    if not settings.bank_slips:
        raise ConfigError(f"{key}.bank_slips: expected at least one slip, got ()")
    for i, s in enumerate(settings.bank_slips):
        check_slip(s, f"{key}.bank_slips[{i}]")
    for i, g in enumerate(settings.generators):
        check_name("generator", g, case.generator_names, f"{key}.generators[{i}]")
    for k in kinds:
        external_generators(case, dataclasses.replace(settings, kind=k))


def check_output_dir(path: Any, key: str) -> Path:
    """``path`` as a folder that can be created or written into, checked without creating anything
    (``envs.paths.check_output_path(path, "dir")``, the one output-path check of the project).

    Raises
    ------
    trainers.logger.LogDirError
        ``path`` is not a path, is a file, lies under a file, or its folder is not writable; the
        message starts with ``key``.
    """
    from envs.errors import OutputPathError
    from envs.paths import check_output_path

    from .logger import LogDirError

    if not isinstance(path, (str, os.PathLike)) or str(path) == "":
        raise LogDirError(f"{key}: expected a folder path, got {path!r}")
    try:
        return check_output_path(path, "dir")
    except OutputPathError as exc:
        raise LogDirError(f"{key}: {exc}") from None


def check_study_output(logdir: Any, out_dir: Any = None) -> Path:
    """The output folder of a study run: ``out_dir`` if given (the study writes there directly),
    else the run folders' root ``logdir`` (:func:`check_output_dir`, keyed by the argument)."""
    return check_output_dir(logdir, "logdir") if out_dir is None else check_output_dir(out_dir, "out_dir")


def check_resume_folder(resume: Any, key: str = "--resume") -> Path:
    """The run folder of a ``--resume`` value (a run folder, or a checkpoint file in its
    ``checkpoints/``), which must exist and hold the run's ``config.json``.

    Raises
    ------
    trainers.checkpoint.CheckpointError
        No such folder or file, or no ``config.json`` in the folder.
    """
    from .checkpoint import CheckpointError

    src = Path(resume)
    if not src.exists():
        raise CheckpointError(f"{key} {str(resume)!r}: no such run folder or checkpoint file")
    folder = src.parent.parent if src.is_file() else src
    if not (folder / "config.json").is_file():
        raise CheckpointError(f"{key} {str(resume)!r}: no config.json in {str(folder)!r} (expected a run folder)")
    return folder
