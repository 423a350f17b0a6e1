"""``python -m torchmpc``: the ``torchmpc`` command line (``trainers.cli``).

The library modules of ``torchmpc`` never import ``envs`` or ``trainers``; only this entry point
does, to give the command that the installed console script also gives.
"""
import sys

from trainers.cli import main

if __name__ == "__main__":
    sys.exit(main())
