"""Physical constants and bases shared by every module of the plant.

See ``envs/README.md`` for the conventions these constants fix.
"""
from __future__ import annotations

import math

#: Nominal system frequency in Hz (the paper's Appendix A: "The normal frequency f_n ... is 60 Hz").
F_NOMINAL: float = 60.0

#: Synchronous angular speed ``OMEGA0 = 2 pi f_n`` in electrical rad/s (the paper's omega_0).
OMEGA0: float = 2.0 * math.pi * F_NOMINAL

#: System power base of the network in MVA (``envs/README.md``).
S_BASE: float = 100.0

__all__ = ["F_NOMINAL", "OMEGA0", "S_BASE"]
