"""epm_mpi: MPI-parallel ensembles of elasto-plastic models of the yielding transition.

Layers, each knowing nothing of the ones above it:
``scene`` (settings) -> ``kernels`` (propagators) -> ``engine`` (numba dynamics)
-> ``protocols`` (one realisation) + ``observables`` (mergeable arrays)
-> ``ensemble`` (MPI) + ``store`` (HDF5) -> ``analysis`` (fits) -> ``cli``.
"""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("epm-mpi")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.1.0+src"

from .scene import Scene, SceneError, load_scene, scene_from_dict  # noqa: E402
from .protocols import Realisation, run_realisation  # noqa: E402

__all__ = ["Scene", "SceneError", "load_scene", "scene_from_dict", "Realisation", "run_realisation", "__version__"]
