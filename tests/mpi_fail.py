"""Test helper: run the epm_mpi CLI with realisation 1 raising on its first chunk.

Used (serially and under ``mpirun -n 2``) to check that an exception on one
rank ends the whole job with a clear message instead of hanging the others.
"""
import sys

from epm_mpi import cli, protocols

_advance = protocols.Realisation.advance


def _failing_advance(self, max_events=None):
    if self.index == 1:
        raise RuntimeError(f"injected failure in realisation {self.index}")
    return _advance(self, max_events)


protocols.Realisation.advance = _failing_advance

if __name__ == "__main__":
    sys.exit(cli.main(sys.argv[1:]))
