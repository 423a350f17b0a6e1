"""Modules whose tensor attributes the compiled kernel binds: a count of their rebindings.

The compiled controller (:mod:`torchmpc.kernel`) works on numpy views of the modules' own
parameter and buffer storage. A tensor attribute that is assigned anew (``m.x_post = t``, a
``reset``, a step of the torch reference) replaces that storage, so the views must be derived
again. :class:`RebindCounted` counts such assignments: the controller compares the counts of
its modules (a few integers) instead of the identity of every bound tensor at each call.

In-place writes (``t.copy_``, ``load_state_dict``, an optimiser step) keep the storage and are
not counted. Code that writes a module's ``_buffers`` or ``_parameters`` dict directly calls
:meth:`RebindCounted.note_rebind`.
"""
from __future__ import annotations

from torch import Tensor, nn

__all__ = ["RebindCounted"]


class RebindCounted(nn.Module):
    """An ``nn.Module`` that counts the assignments of tensor attributes (:attr:`rebinds`)."""

    def __setattr__(self, name: str, value) -> None:
        if isinstance(value, Tensor):
            d = self.__dict__
            d["_rebinds"] = d.get("_rebinds", 0) + 1
        super().__setattr__(name, value)

    def note_rebind(self) -> None:
        """Count a rebinding made by writing the module's tensor dicts directly."""
        d = self.__dict__
        d["_rebinds"] = d.get("_rebinds", 0) + 1

    @property
    def rebinds(self) -> int:
        """How often a tensor attribute of this module was assigned anew (not its submodules')."""
        return self.__dict__.get("_rebinds", 0)
