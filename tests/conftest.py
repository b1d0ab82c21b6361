"""Test configuration shared by every test module.

pytest-mpi (in the ``test`` extra) skips every test marked ``mpi`` unless
pytest is given ``--with-mpi`` under ``mpirun``. epm_mpi's MPI tests are
different: they are serial tests that start ``mpirun -n 2 python -m epm_mpi
...`` themselves (see tests/mpi_helpers.py), so a plain ``python -m pytest``
must run them. Without ``--with-mpi``/``--only-mpi`` the pytest-mpi plugin
object is therefore unregistered; with them it works as documented (and the
subprocess tests skip themselves, since they must not nest mpirun).
"""
import pytest


@pytest.hookimpl(trylast=True)
def pytest_configure(config):
    opt = config.getoption
    if opt("--with-mpi", default=False) or opt("--only-mpi", default=False):
        return
    pm = config.pluginmanager
    for plugin in list(pm.get_plugins()):
        if type(plugin).__name__ == "MPIPlugin" and type(plugin).__module__ == "pytest_mpi":
            pm.unregister(plugin)
