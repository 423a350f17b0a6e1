"""The compiler of the plant's equations, and the batch form of a compiled scalar equation.

Every component module (``envs.dfig``, ``envs.rsc_pi``, ``envs.converter``, ``envs.turbine``,
``envs.sg``, ``envs.sg_controls``) states its equations once, as scalar functions compiled with
:data:`njit` on a packed float64 parameter vector that the module builds from its parameter
dataclass. The compiled plant kernel (``envs.plant_kernel``) calls them; the module's public
array functions call the same functions, one element at a time (:func:`elementwise`) or on the
element the caller gave.

Compilation: ``numba.njit(cache=True)`` (compiled once per machine, cached on disk), without
``fastmath`` or ``parallel``: IEEE float64 arithmetic in the written order, independent of the
thread count. ``NUMBA_DISABLE_JIT=1`` runs the same functions as plain Python (the equality test
of the kernel, ``tests/test_plant_kernel.py``).
"""
from __future__ import annotations

import numba
import numpy as np

__all__ = ["njit", "elementwise", "python_form"]

njit = numba.njit(cache=True)
"""The decorator of every compiled plant function (``numba.njit(cache=True)``, no fastmath)."""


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
