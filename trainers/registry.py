"""The two registries of the trainers layer: controllers and studies (experiments).

Everything that lists controllers or studies reads them from here: the command line
(``torchmpc run --controller``, its ``--help``, ``torchmpc list``), ``--controller all``,
``ControllerSettings.kind``, ``trainers.controller_factory.make_controller`` and the report of
``torchmpc reproduce``.

Controllers
-----------
``@register_controller(name, label=..., description=..., machines=("dfig",), builtin=False)``
on a function ``build(kind, env, settings, case) -> trainers.adapter.Adapter``. ``builtin``: the
controller is the plant's own controls (the env has no external generator); otherwise the
controller drives the generators of ``settings.generators`` (default: every DFIG of the case).
``machines``: the generator kinds it can drive (``"dfig"``, ``"sg"``); an experiment's
``--controller all`` is every registered controller for its machines
(:func:`controller_names`). The built-in controllers (``adm``, ``bdm``, ``pi``, ``avr-pss``) are
registered in ``trainers.controller_factory``; another package's controllers are found through the
entry-point group ``torchmpc.controllers`` (each entry names a module that registers them).

Studies
-------
``@register_study(name, description, config_cls, validate)`` on the run function
``run_fn(cfg, opts) -> list[RunRecord]`` (``trainers.experiments`` documents the contract);
``register(name, description, config_cls, run_fn, validate)`` is the same as a call. The studies
are found by :func:`load_studies`: every module of the package ``trainers.studies`` (among them the
``mppt`` experiment, ``trainers.studies.mppt``) and every module named by an installed package's entry point
of the group ``torchmpc.studies``. A new study is one file in ``trainers/studies/`` with one
decorator (``trainers/README.md``, "Adding a controller or a study").
"""
from __future__ import annotations

import dataclasses
import importlib
import pkgutil
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

__all__ = ["ControllerEntry", "register_controller", "unregister_controller", "controller", "controller_names",
           "controller_table", "Experiment", "UnknownExperimentError", "register", "register_study", "unregister",
           "get", "names", "describe", "load_studies", "CONTROLLER_ENTRY_POINTS", "STUDY_ENTRY_POINTS"]

#: the entry-point groups of controllers and studies in other packages (each entry names a module
#: that registers them when imported)
CONTROLLER_ENTRY_POINTS = "torchmpc.controllers"
STUDY_ENTRY_POINTS = "torchmpc.studies"


def _entry_point_modules(group: str) -> list:
    from importlib.metadata import entry_points

    return [ep.value.split(":")[0] for ep in entry_points(group=group)]
MACHINES = ("dfig", "sg")


# ============================================================================ controllers
@dataclass(frozen=True)
class ControllerEntry:
    """A registered controller (module docstring)."""

    name: str
    label: str
    description: str
    build: Callable
    machines: tuple = ("dfig",)
    builtin: bool = False


_CONTROLLERS: dict[str, ControllerEntry] = {}


def register_controller(name: str, *, label: str, description: str, machines: Sequence[str] = ("dfig",),
                        builtin: bool = False) -> Callable:
    """Decorator: register ``build(kind, env, settings, case) -> Adapter`` as controller ``name``
    (a name registered again is replaced)."""
    if not isinstance(name, str) or not name or name == "all" or "," in name:
        raise ValueError(f"controller name: expected a non-empty string other than 'all', without commas, "
                         f"got {name!r}")
    bad = [m for m in machines if m not in MACHINES]
    if bad or not machines:
        raise ValueError(f"controller {name!r}: machines: expected some of {', '.join(MACHINES)}, got {list(machines)}")

    def deco(build: Callable) -> Callable:
        if not callable(build):
            raise TypeError(f"controller {name!r}: expected a build function, got {build!r}")
        _CONTROLLERS[name] = ControllerEntry(name, label, description, build, tuple(machines), bool(builtin))
        return build

    return deco


def unregister_controller(name: str) -> None:
    """Remove controller ``name`` (KeyError if it is not registered)."""
    _load_controllers()
    del _CONTROLLERS[name]


_loaded: set = set()


def _load_once(what: str, modules: Callable[[], list]) -> None:
    if what in _loaded:
        return
    _loaded.add(what)
    try:
        for mod in modules():
            importlib.import_module(mod)
    except BaseException:
        _loaded.discard(what)
        raise


def _load_controllers() -> None:
    # the built-in controllers first (trainers.controller_factory registers them), then other packages'
    _load_once("controllers", lambda: ["trainers.controller_factory"] + _entry_point_modules(CONTROLLER_ENTRY_POINTS))


def controller_names(machine: Optional[str] = None) -> tuple:
    """The registered controllers in registration order (``machine``: only those for it)."""
    _load_controllers()
    return tuple(n for n, e in _CONTROLLERS.items() if machine is None or machine in e.machines)


def controller(name: str) -> ControllerEntry:
    """The entry of controller ``name``.

    Raises
    ------
    trainers.controller_settings.ControllerError
        No controller of that name (the nearest and the list).
    """
    _load_controllers()
    if name not in _CONTROLLERS:
        from .controller_settings import ControllerError
        from .validation import nearest

        known = list(_CONTROLLERS)
        raise ControllerError(f"unknown controller {name!r}; nearest: {nearest(str(name), known)!r}; "
                              f"expected one of {', '.join(known)}")
    return _CONTROLLERS[name]


def controller_table() -> str:
    """The registered controllers as a markdown table (name, label, machines, description)."""
    _load_controllers()
    rows = ["| controller | name | drives | description |", "|---|---|---|---|"]
    for e in _CONTROLLERS.values():
        drives = "built-in controls" if e.builtin else ", ".join(e.machines)
        rows.append(f"| `{e.name}` | {e.label} | {drives} | {e.description} |")
    return "\n".join(rows)


# ============================================================================ studies
class UnknownExperimentError(KeyError):
    """No experiment of that name is registered."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown experiment"


@dataclass(frozen=True)
class Experiment:
    """A registered experiment: ``name``, one-line ``description``, ``config_cls``, ``run_fn``,
    ``validate`` (``trainers.experiments``)."""

    name: str
    description: str
    config_cls: type
    run_fn: Callable
    validate: Callable


_STUDIES: dict[str, Experiment] = {}


def register(name: str, description: str, config_cls: type, run_fn: Callable, validate: Callable) -> Experiment:
    """Register (or replace) an experiment; returns it."""
    if not dataclasses.is_dataclass(config_cls):
        raise TypeError(f"config_cls of {name!r} must be a dataclass, got {config_cls!r}")
    for what, fn in (("run_fn", run_fn), ("validate", validate)):
        if not callable(fn):
            raise TypeError(f"{what} of {name!r} must be callable, got {fn!r}")
    exp = Experiment(name, description, config_cls, run_fn, validate)
    _STUDIES[name] = exp
    return exp


def unregister(name: str) -> None:
    """Remove experiment ``name`` (KeyError if it is not registered)."""
    load_studies()
    del _STUDIES[name]


def register_study(name: str, description: str, config_cls: type, validate: Callable) -> Callable:
    """Decorator form of :func:`register` on the run function."""
    def deco(run_fn: Callable) -> Callable:
        register(name, description, config_cls, run_fn, validate)
        return run_fn

    return deco


def _study_modules() -> list:
    import trainers.studies as pkg

    mods = [f"{pkg.__name__}.{m.name}" for m in pkgutil.iter_modules(pkg.__path__)]
    return mods + _entry_point_modules(STUDY_ENTRY_POINTS)


def load_studies() -> None:
    """Import the study modules (module docstring) so that they register themselves (once)."""
    _load_once("studies", _study_modules)


def get(name: str) -> Experiment:
    """The experiment ``name``; :class:`UnknownExperimentError` (the list) if none."""
    load_studies()
    if name not in _STUDIES:
        from .validation import nearest

        raise UnknownExperimentError(f"unknown experiment {name!r}; nearest: {nearest(str(name), list(_STUDIES))!r}; "
                                     f"known: {', '.join(sorted(_STUDIES))}")
    return _STUDIES[name]


def names() -> list:
    """The registered experiments, sorted."""
    load_studies()
    return sorted(_STUDIES)


def describe() -> list:
    """``[(name, description), ...]`` sorted by name."""
    return [(n, _STUDIES[n].description) for n in names()]
