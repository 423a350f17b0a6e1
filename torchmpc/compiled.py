"""The compiled backend of the controllers: :mod:`torchmpc.kernel` bound to a controller's storage.

:class:`KernelBinding` holds numpy views of the controller's own parameter and state tensors
(``Tensor.numpy()`` shares memory; the float64 state buffers, :data:`torchmpc.kernel.STATE`,
are made views of one storage, passed as one argument), the kernel's constants (operators,
bounds, scales, the state reference and the float options: copies, packed in one vector,
:data:`torchmpc.kernel.CONSTS`) and int options (with the layout of both), the caller's input
views and preallocated outputs, so that one call costs the kernel and the argument passing only
(numba's call costs per array argument). It is derived
again when a bound tensor was assigned anew (:class:`torchmpc.storage.RebindCounted`: the
modules' rebinding counts are compared at each call, :func:`binding`) and after
``BankController.restore``; an in-place write to a constant buffer outside ``restore`` is not
seen by the compiled backend.

The outputs of a compiled step (:class:`KernelBinding.step`) and of a compiled update
(``E``) are persistent views of the binding's storage: the next call overwrites them.
``ADMMPC.step`` / ``ADMMPC.learn`` return copies; ``step_trusted``, ``learn_guarded`` and
``filter_step`` (the hot path) return the views.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from . import kernel
from .errors import NonFiniteError, ShapeError

__all__ = ["KernelBinding", "binding"]

#: the bound state tensors: (submodule, buffer name), "" = the controller itself; ADM-MPC's stored
#: prediction inputs (``p_*``) and BDM-MPC's log-probabilities where the controller has them
_STATE = (("kalman", "x_post"), ("kalman", "x_prior"), ("kalman", "e"), ("kalman", "steps"), ("", "u_prev"),
          ("", "h_x_prev"), ("", "k"), ("", "p_feat"), ("", "p_x"), ("", "p_up"), ("", "p_hx"), ("", "p_hy"),
          ("", "p_R"), ("", "p_valid"), ("weighting", "log_p"), ("weighting", "K"))


def _key(mods) -> tuple:
    a, b, c, d = mods
    return (a.__dict__.get("_rebinds", 0), b.__dict__.get("_rebinds", 0), c.__dict__.get("_rebinds", 0),
            d.__dict__.get("_rebinds", 0))


def binding(ctrl) -> "KernelBinding":
    """The controller's binding, derived again if one of its modules rebound a tensor."""
    kb = ctrl.__dict__["_kbind"]
    if kb is None or kb.key != _key(kb.mods):
        kb = ctrl.__dict__["_kbind"] = KernelBinding(ctrl)
    return kb


class KernelBinding:
    """The kernel's views of one controller's state (ADM-MPC or BDM-MPC), its constants, options
    and outputs."""

    #: the last step's outputs ``(u, y_pred, weights, innovations, dU, y_bar)``, views of the output storage
    views: tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]

    def __init__(self, ctrl):
        m = ctrl._modules
        adm = ctrl.learns
        wmod = m["network"] if adm else m["weighting"]
        self.mods = (ctrl, m["kalman"], m["mpc"], wmod)
        dicts = {"": ctrl._buffers, "kalman": m["kalman"]._buffers, "weighting": wmod._buffers}
        B, nu, n, ny, Np, nxa, nx = ctrl.B, ctrl.nu, ctrl.n, ctrl.ny, ctrl.Np, ctrl.bank.nxa, ctrl.bank.nx
        f64 = torch.float64
        scratch = {"p_feat": (B, 0), "p_x": (B, n, nxa), "p_up": (B, nu), "p_hx": (B, n, nx), "p_hy": (B, n, ny),
                   "p_R": (B, Np, ny), "p_valid": (), "log_p": (B, n), "K": ()}
        src = [dicts[mod][name] if name in dicts[mod] else      # scratch: what this controller does not have
               torch.zeros(scratch[name], dtype=torch.bool if name == "p_valid" else f64) for mod, name in _STATE]
        where = {name: i for i, (_, name) in enumerate(_STATE)}
        packed = [where[name] for name, _ in kernel.STATE]
        S = torch.empty(sum(src[i].numel() for i in packed), dtype=f64)
        off = 0
        for i, (mod, name) in enumerate(_STATE):   # own, contiguous storage (a torch step may leave aliases and views)
            t = src[i]
            if i in packed:                        # a view of the one float64 state storage S
                new = S[off:off + t.numel()].view(t.shape).copy_(t)
                off += t.numel()
            else:
                new = torch.empty(t.shape, dtype=t.dtype).copy_(t)
            if name in dicts[mod]:
                dicts[mod][name] = new
            src[i] = new
        st = [t.numpy() for t in src]
        self.key = _key(self.mods)
        for i in (3, 6, 13):                                   # 0-dim counters and flag as (1,) views
            st[i] = st[i].reshape(1)
        self.p_R = st[12]                                      # (B, Np, ny)
        st[12] = st[12].reshape(B, -1)                         # p_R as (B, Np*ny)
        self.k, self.p_feat, self.p_valid = st[6], st[7], st[13]
        Kb = st[15].reshape(-1)                                # the Bayesian factor, flattened (a view)
        self.mpc = mpc = m["mpc"]
        xr = mpc.reference_rows.numpy()
        ops = mpc.kernel_operators()
        iopt = np.zeros(kernel.N_IOPT + 4 * (len(kernel.CONSTS) + len(kernel.STATE)), dtype=np.int64)
        fopt = np.zeros(6)
        iopt[4] = mpc.bounded
        iopt[5] = mpc.qp_max_iter
        if adm:
            net = wmod
            prior = net.prior
            c = net.output_bound
            iopt[0] = 0 if net.hidden == "tanh" else 1
            iopt[1] = kernel.PATH_CODES[ctrl._path]
            iopt[2] = prior is not None
            iopt[3] = 0 if prior is None else prior.feature_index
            iopt[10] = net.Q
            fopt[:4] = (0.0 if c is None else c, net.w_min, 1.0 if prior is None else prior.width,
                        1.0 if prior is None else prior.feature_scale)
            prior_S = np.zeros(n) if prior is None else np.array(prior.bank_slips, dtype=np.float64)
            self.theta_p = theta_p = net._parameters["theta"]
            theta = theta_p.detach().numpy()
            fscale = ctrl._fscale.numpy()
        else:
            iopt[8] = 1                                        # no features
            iopt[11] = 1
            iopt[12] = wmod.K.dim()
            fopt[4:] = (wmod.delta, wmod.floor_tol)
            prior_S, theta, fscale, self.theta_p = np.zeros(n), np.zeros((1, 0)), np.zeros(0), None
        self.iopt = iopt
        kal = m["kalman"]
        a = lambda t: t.detach().contiguous().numpy()  # noqa: E731
        T = lambda x: np.ascontiguousarray(x.transpose(0, 2, 1))  # noqa: E731  (inner loops over outputs)
        bf = ctrl._buffers
        consts = (T(a(bf["_Mall"])), a(bf["_Hc"]), a(kal.H), a(kal.g), a(kal.L), fscale, T(ops["Z"]), ops["c"],
                  ops["Theta"], ops["wy"], ops["wu"], ops["lb"], ops["ub"], xr, prior_S,
                  bf["J_sign"].numpy() if adm else np.zeros((0, 0)), fopt)
        self._layout(kernel.CONSTS, consts, iopt, 0)
        self.C = np.concatenate([np.ravel(x).astype(np.float64, copy=False) for x in consts])
        self._layout(kernel.STATE, [st[i] for i in packed], iopt, len(kernel.CONSTS))
        self.S = S.numpy()
        self.theta = theta
        self.theta_shape = theta.shape
        self.Kb = Kb
        self.steps = st[3]
        # preallocated outputs: u, w, e, dU, ybar concatenated over the batch, and their tensor views
        sizes = (B * nu, B * n, B * n * ny, B * mpc.m, B * mpc.P)
        o = np.cumsum((0,) + sizes)
        self.out = np.empty(o[-1])
        self.views = self._views(self.out, o, (B, nu, n, ny, Np, mpc.Nu))
        self._o, self._dims = o, (B, nu, n, ny, Np, mpc.Nu)
        self.E = np.empty(B)
        self.E_t = torch.from_numpy(self.E)
        self.zero_slip = torch.zeros(B, dtype=f64)
        self._opt_views = [None] * 4
        self._y_shape, self._i_shape, self._none = (B, ny), (B, ctrl.ni), np.empty(0)
        self.inputs = [None] * 8     # the caller's y, i_T, slip, R and their numpy views (kept while the same)

    @staticmethod
    def _layout(specs, arrays, iopt, j0) -> None:
        """The layout of ``arrays`` (:data:`torchmpc.kernel.CONSTS` or ``STATE``), consecutive in one
        float64 vector, written to ``iopt`` from the slot ``j0`` on: offset and dimensions of each."""
        off = 0
        for j, ((name, ndim), x) in enumerate(zip(specs, arrays), j0):
            if x.ndim != ndim:
                raise ValueError(f"kernel array {name}: expected {ndim} dimensions, got shape {x.shape}")
            i = kernel.N_IOPT + 4 * j
            iopt[i] = off
            iopt[i + 1:i + 1 + ndim] = x.shape
            off += x.size

    @staticmethod
    def _views(out, o, dims) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        B, nu, n, ny, Np, Nu = dims
        f = torch.from_numpy
        yb = out[o[4]:o[5]].reshape(B, Np, ny)
        return (f(out[:o[1]].reshape(B, nu)), f(yb[:, 0]), f(out[o[1]:o[2]].reshape(B, n)),
                f(out[o[2]:o[3]].reshape(B, n, ny)), f(out[o[3]:o[4]].reshape(B, Nu, nu)), f(yb))

    def output_copies(self) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Copies of the last step's outputs ``(u, y_pred, weights, innovations, dU, y_bar)``."""
        return self._views(self.out.copy(), self._o, self._dims)

    def _input_views(self, y, i_T, slip, R):
        c = self.inputs
        if c[0] is not y or c[2] is not i_T or c[4] is not slip or c[6] is not R:
            c[:] = [y, y.numpy(), i_T, i_T.numpy(), slip, slip.numpy(), R, R.numpy()]
        return c

    def inputs_finite(self, y, i_T, R, slip) -> bool:
        """Whether the step's inputs are all finite (one compiled test on their numpy views)."""
        c = self._input_views(y, i_T, self.zero_slip if slip is None else slip, R)
        return kernel.all_finite(c[1], c[3], c[5], c[7])

    def filter_step(self, y, i_T) -> None:
        """``kernel.filter_step`` on the bound state; ``y (B, ny)``, ``i_T (B, ni)`` float64 tensors.

        Raises
        ------
        ShapeError, NonFiniteError
            Another shape or dtype; NaN or infinite entries (nothing is written).
        """
        c = self.inputs
        if c[0] is not y or c[2] is not i_T:
            for name, t, shape in (("y", y, self._y_shape), ("i_T", i_T, self._i_shape)):
                if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape or t.dtype != torch.float64:
                    raise ShapeError(f"{name}: expected a float64 tensor of shape {shape}, got "
                                     f"{getattr(t, 'dtype', type(t).__name__)} {tuple(getattr(t, 'shape', ()))}")
            c[:4] = [y, y.detach().numpy(), i_T, i_T.detach().numpy()]
        if not kernel.all_finite(c[1], c[3], self._none, self._none):
            raise NonFiniteError("y or i_T contains NaN or infinity (measurements must be finite)")
        kernel.filter_step(c[1], c[3], self.k, self.steps, self.C, self.S, self.iopt)

    def step(self, y, i_T, R, slip, features) -> int:
        """``kernel.adm_step`` on the bound state (outputs in :attr:`views`); its return code."""
        iopt, mpc = self.iopt, self.mpc
        iopt[5], iopt[9] = mpc.qp_max_iter, mpc.on_qp_failure == "raise"
        if iopt[11] == 0:
            iopt[8] = features is not None
        if features is not None:
            np.copyto(self.p_feat, features.numpy())
        c = self._input_views(y, i_T, self.zero_slip if slip is None else slip, R)
        np.copyto(self.p_R, c[7])                           # the reference of this step
        return kernel.adm_step(c[1], c[3], c[5], self.k, self.steps, self.C, self.S, self.theta, self.Kb, iopt,
                               self.p_valid, self.out)

    def learn(self, y, grad_limit: float, opt, record: tuple):
        """``kernel.adm_learn`` on the bound state with the optimiser's hyper-parameters and
        momentum buffer: ``(E view or None, grad_norm, status, recorded gradients or None)``."""
        if not self.p_valid[0]:                  # no pending prediction
            return None, math.nan, "none", None
        iopt = self.iopt
        iopt[5] = self.mpc.qp_max_iter
        theta_p = self.theta_p
        state = opt.state[theta_p]
        buf_t = state.get("momentum_buffer")
        g_t = theta_p.grad
        first = buf_t is None
        m = self._opt_views                      # numpy views of the buffer and gradient, kept while the same
        if m[0] is not buf_t or m[2] is not g_t:
            m[:] = [buf_t, None if first else buf_t.numpy(), g_t, None if g_t is None else g_t.numpy()]
        buf = np.zeros(self.theta_shape) if first else m[1]
        grad = np.empty(self.theta_shape) if g_t is None else m[3]
        group = opt.param_groups[0]
        c = self.inputs
        yn = c[1] if c[0] is y else y.numpy()
        E, C, S, theta, p_valid = self.E, self.C, self.S, self.theta, self.p_valid
        rec = None
        if record:        # diagnostics: each recorded path's gradient, not applied
            rec = {}
            for path in record:
                io = iopt.copy()
                io[1] = kernel.PATH_CODES[path]
                g = np.empty(self.theta_shape)
                kernel.adm_learn(yn, 0.0, 0.0, 0.0, True, False, C, S, theta, io, p_valid, buf, g, E)
                rec[path] = torch.from_numpy(g)
        status, gn = kernel.adm_learn(yn, float(grad_limit), float(group["lr"]), float(group["momentum"]), first,
                                      True, C, S, theta, iopt, p_valid, buf, grad, E)
        if status == 0:
            return None, math.nan, "none", rec
        if status == 2:
            return None, math.nan, "nonfinite", rec
        if status == 1:
            if first:
                state["momentum_buffer"] = torch.from_numpy(buf)
            if g_t is None:
                theta_p.grad = torch.from_numpy(grad)
        return self.E_t, gn, kernel.STATUS[status], rec
