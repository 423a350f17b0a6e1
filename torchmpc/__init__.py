"""torchmpc: adaptive multiple-model MPC (ADM-MPC) as a PyTorch library.

The controller library takes plain matrices and never imports :mod:`envs`.
"""

__version__ = "0.1.0"
