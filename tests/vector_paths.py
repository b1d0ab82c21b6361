"""The other vector path of this machine, for the tests that must give the same bits on every x86-64 CPU.

numpy dispatches its vectorised loops (power, cos, log, ...) at run time by CPU feature groups; numba compiles
the engine for the host CPU. ``other_path()`` gives the environment that makes this machine take the path of
the CPU generation below its own: ``NPY_DISABLE_CPU_FEATURES`` turns numpy's top dispatch group off (on an
AVX-512 machine, ``X86_V4 AVX512_ICL AVX512_SPR`` leaves the AVX2 loops; on an AVX2 machine, ``X86_V3`` leaves
the baseline), and ``NUMBA_CPU_NAME`` compiles the engine for that generation (``haswell``: AVX2, no
AVX-512; ``nehalem``: SSE4.2). Run as a script, ``python tests/vector_paths.py NAME`` prints the value of
NAME in that environment (for .ci/run's second pass).
"""
from __future__ import annotations

import sys


def features() -> dict:
    from numpy._core._multiarray_umath import __cpu_features__
    return dict(__cpu_features__)


def other_path() -> dict[str, str] | None:
    """The environment of the path below this machine's (None on a CPU without AVX2: nothing below to take)."""
    f = features()
    if f.get("X86_V4") or f.get("AVX512_SKX"):
        return {"NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR", "NUMBA_CPU_NAME": "haswell"}
    if f.get("X86_V3") or f.get("AVX2"):
        return {"NPY_DISABLE_CPU_FEATURES": "X86_V3", "NUMBA_CPU_NAME": "nehalem"}
    return None


def disabled_groups() -> list[str]:
    """The feature groups NPY_DISABLE_CPU_FEATURES names in this process's environment."""
    import os
    return os.environ.get("NPY_DISABLE_CPU_FEATURES", "").replace(",", " ").split()


if __name__ == "__main__":
    env = other_path()
    if env is None:
        sys.exit("vector_paths: this CPU has no AVX2: there is no lower vector path to take")
    print(env[sys.argv[1]])
