"""Engine benchmark (exact engine rates against a bare loop; FFT path in a flowing scene).

Same as `python -m epm_mpi bench --engine --fft [options]`; see epm_mpi/bench.py.
"""
import sys

from epm_mpi.bench import main

if __name__ == "__main__":
    sys.exit(main((["--engine", "--fft"] if not any(a in sys.argv for a in ("--engine", "--fft")) else [])
                  + sys.argv[1:]))
