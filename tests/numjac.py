"""The central-difference Jacobian the component tests compare analytic blocks against."""
import numpy as np


def central_jacobian(f, x0, h=1e-6, relative=False):
    """Jacobian of ``f`` at ``x0`` by central differences (columns = inputs).

    The step is ``h`` or, with ``relative``, ``h * max(1, |x0_j|)``.
    """
    x0 = np.asarray(x0, float)
    f0 = np.asarray(f(x0))
    J = np.zeros((f0.size, x0.size))
    for j in range(x0.size):
        e = np.zeros_like(x0)
        e[j] = h * max(1.0, abs(x0[j])) if relative else h
        J[:, j] = (np.asarray(f(x0 + e)) - np.asarray(f(x0 - e))) / (2 * e[j])
    return J
