"""Whether the engine's numba kernels will be compiled on this run (their on-disk cache is cold), so that
the first run can say why it is silent for a minute."""
from __future__ import annotations

import os


# Every run's event loop goes through this kernel, and compiling it (with the kernels it calls) is most of a
# first run's silent minute; kernels of rarer paths (far field, threads) compile later, in seconds.
DRIVER = ("epm_mpi.engine.core", "run_chunk")


def cold() -> bool:
    """True when the driver kernel has no index file in its numba cache directory (never compiled here, the
    cache was cleared, or NUMBA_CACHE_DIR points elsewhere). Numba's cache layout is private: if it cannot be
    inspected, False (say nothing rather than something wrong)."""
    try:
        import importlib
        disp = getattr(importlib.import_module(DRIVER[0]), DRIVER[1])
        return not os.path.exists(disp._cache._cache_file._index_path)
    except Exception:  # noqa: BLE001 - a notice must never stop a run
        return False


def notice() -> str | None:
    """The line printed before a first compile, or None when the kernels are cached."""
    if not cold():
        return None
    where = os.environ.get("NUMBA_CACHE_DIR") or "the package's __pycache__ directories"
    return ("compiling the engine's numba kernels for this machine: about a minute of silence, once; later runs "
            f"load them from the cache ({where})")


def announce(log) -> None:
    """Log :func:`notice` at INFO level when there is one."""
    msg = notice()
    if msg is not None:
        log.info(msg)
