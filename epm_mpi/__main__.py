"""``python -m epm_mpi``: see :mod:`epm_mpi.cli`."""
import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
