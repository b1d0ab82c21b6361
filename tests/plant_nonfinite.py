"""Run one realisation with a planted non-finite (or degenerate) state; used by tests/test_extremes.py in a
subprocess, so that an engine call that never returns fails the test by a timeout instead of hanging it.

argv: PLANT[,PLANT...] OVERRIDE... ; prints "ready" once the engine is compiled, then per plant a line
"PLANT error SECONDS MESSAGE" or "PLANT done SECONDS"."""
import sys
import time

import numpy as np

from epm_mpi.engine import core, interface
from epm_mpi.protocols import EngineError, Realisation
from epm_mpi.scene import scene_from_dict


def plant(r: Realisation, what: str) -> None:
    if what == "nan":  # one site
        r.state.stress[r.N // 2] = np.nan
    elif what == "inf":
        r.state.stress[r.N // 2] = np.inf
    elif what == "all_nan":  # what an overflowing projection of the conserved modes left
        r.state.stress[:] = np.nan
    elif what == "threshold_nan":
        r.state.scalars[core.THR] = np.nan
    elif what == "delta_zero":  # a finite, degenerate search width
        r.state.scalars[core.DELTA] = 0.0
    else:
        raise SystemExit(f"unknown plant {what}")
    r.state.int_scalars[core.NUNST] = interface.rebuild_unstable(r.state, r.state.scalars[core.THR])


def main(plants, *over):
    sc = scene_from_dict({}, list(over))
    Realisation(sc, 1).advance(1000)  # compile (or load) the engine before the clock starts
    print("ready", flush=True)
    for what in plants.split(","):
        r = Realisation(sc, 0)
        plant(r, what)
        t0 = time.monotonic()
        try:
            r.run()
        except EngineError as exc:
            print(f"{what} error {time.monotonic() - t0:.3f} {exc}", flush=True)
            continue
        print(f"{what} done {time.monotonic() - t0:.3f}", flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:])
