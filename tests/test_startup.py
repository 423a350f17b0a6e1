"""Start-up cost of the controller library: building a controller does not import ``torch._dynamo``.

``torch.optim`` guards its parameter-group setup against ``torch.compile`` by importing
``torch._dynamo`` at the first optimiser construction (~3 s); the library does not use the
compiler, and its optimiser (``torchmpc.learning.MomentumSGD``) is set up without the guard
(its steps: ``tests/test_learning.py``; its state across a checkpoint: ``tests/test_controller.py``).
"""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow          # a fresh interpreter: torch's import, several seconds
def test_compiled_controller_does_not_import_dynamo():
    """A compiled ADM-MPC built, stepped and updated online in a fresh interpreter."""
    code = ("import sys, torch\n"
            "from torchmpc.testing import synthetic_controller_inputs\n"
            "ctrl, _, inp = synthetic_controller_inputs(1)\n"
            "assert ctrl.backend == 'compiled'\n"
            "for k in range(3):\n"
            "    res = ctrl.step(inp['y'], inp['i_T'], inp['r'], slip=inp['slip'])\n"
            "assert res.loss is not None\n"
            "print('torch._dynamo' in sys.modules)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().splitlines()[-1] == "False"
