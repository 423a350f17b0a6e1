"""The compiler of the plant's equations, and the batch form of a compiled scalar equation.

Every component module (``envs.dfig``, ``envs.frt``, ``envs.rsc_pi``, ``envs.converter``, ``envs.turbine``,
``envs.sg``, ``envs.sg_controls``) states its equations once, as scalar functions compiled with
:data:`njit` on a packed float64 parameter vector that the module builds from its parameter
dataclass. The compiled plant kernel (``envs.plant_kernel``) calls them; the module's public
array functions call the same functions, one element at a time (:func:`elementwise`) or on the
element the caller gave.

Compilation: ``numba.njit(cache=True)`` (compiled once per machine, cached on disk), without
``fastmath`` or ``parallel``: IEEE float64 arithmetic in the written order, independent of the
thread count. ``NUMBA_DISABLE_JIT=1`` runs the same functions as plain Python (the equality test
of the kernel, ``tests/test_plant_kernel.py``).

Cache: numba re-compiles a cached function when its own file changes, not when a function it
calls (in another file) does; the plant kernel calls every component module. So the compiled
plant functions are cached in a folder named by a hash of all the modules in
:data:`COMPILED_MODULES` (:func:`cache_dir`): an edit of any equation starts a fresh cache.
"""
from __future__ import annotations

import hashlib
import os

import numba
import numpy as np

__all__ = ["njit", "elementwise", "python_form", "cache_dir", "COMPILED_MODULES"]

COMPILED_MODULES = ("scalar", "dfig", "frt", "rsc_pi", "converter", "turbine", "sg", "sg_controls", "stator_network",
                    "integrate", "plant_kernel")
"""The ``envs`` modules whose compiled functions call each other (the key of :func:`cache_dir`)."""


def cache_dir(sources, base: str | None = None) -> str:
    """The cache folder of the compiled plant functions for the given module source texts
    (bytes): ``<base>/envs-<sha256 of the sources, 16 hex digits>``; ``base`` defaults to
    ``$NUMBA_CACHE_DIR`` or ``~/.cache/torchmpc/numba``."""
    h = hashlib.sha256()
    for src in sources:
        h.update(hashlib.sha256(src).digest())
    if base is None:
        base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "torchmpc", "numba")
    return os.path.join(base, "envs-" + h.hexdigest()[:16])


def _module_sources():
    here = os.path.dirname(os.path.abspath(__file__))
    out = []
    for m in COMPILED_MODULES:
        with open(os.path.join(here, m + ".py"), "rb") as f:
            out.append(f.read())
    return out


_CACHE_DIR = cache_dir(_module_sources())


def njit(fn):
    """The decorator of every compiled plant function: ``numba.njit(cache=True)`` (no fastmath),
    cached under :func:`cache_dir` of the present sources."""
    old = numba.config.CACHE_DIR
    numba.config.CACHE_DIR = _CACHE_DIR
    try:
        return numba.njit(cache=True)(fn)
    finally:
        numba.config.CACHE_DIR = old


def elementwise(fn, *args, const=()):
    """``fn(*element, *const)`` for every element of the broadcast ``args`` (``fn`` a scalar
    function returning a float or a tuple of floats; ``const`` passed as they are, e.g. a packed
    parameter vector); returns an array of the broadcast shape, or a tuple of them."""
    arrs = np.broadcast_arrays(*[np.asarray(a, dtype=float) for a in args])
    shape = arrs[0].shape
    flat = [a.ravel().tolist() for a in arrs]
    vals = [fn(*e, *const) for e in zip(*flat)]
    if vals and isinstance(vals[0], tuple):
        return tuple(np.array([v[i] for v in vals], dtype=float).reshape(shape) for i in range(len(vals[0])))
    return np.array(vals, dtype=float).reshape(shape)


def python_form(fn):
    """The plain-Python function behind a compiled one (itself when compilation is disabled):
    the same equations, applied by numpy to whole arrays when they have no branch."""
    return getattr(fn, "py_func", fn)
