"""Weak scaling of the MPI ensemble (realisations per hour, NP ranks against 1).

Same as `python -m epm_mpi bench --ensemble [options]`; see epm_mpi/bench.py.
"""
import sys

from epm_mpi.bench import main

if __name__ == "__main__":
    sys.exit(main(["--ensemble"] + sys.argv[1:]))
