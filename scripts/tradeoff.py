"""The speed/accuracy table of docs/performance.md.

Same as `python -m epm_mpi bench --tradeoff [options]`; see epm_mpi/bench.py.
"""
import sys

from epm_mpi.bench import main

if __name__ == "__main__":
    sys.exit(main(["--tradeoff"] + sys.argv[1:]))
