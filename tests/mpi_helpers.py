"""Helpers shared by the ensemble/store/cli/restart tests: run ``python -m epm_mpi`` as a subprocess,
serially or under ``mpirun -n N``, with the source tree on PYTHONPATH when the package is not installed."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable


def find_mpirun() -> str | None:
    """mpirun next to this Python (the venv's `mpich` wheel) first, then PATH."""
    here = Path(sys.executable).parent
    for name in ("mpirun", "mpiexec"):
        if (here / name).exists():
            return str(here / name)
    for name in ("mpirun", "mpiexec"):
        w = shutil.which(name)
        if w:
            return w
    return None


MPIRUN = find_mpirun()


def _inside_mpi() -> bool:
    return any(k in os.environ for k in ("PMI_RANK", "PMIX_RANK", "OMPI_COMM_WORLD_RANK"))


def needs_mpirun(fn):
    """Mark a serial test that starts `mpirun -n 2` itself (marker `mpi`; skipped without mpirun or under mpirun)."""
    import pytest
    fn = pytest.mark.skipif(MPIRUN is None, reason="no mpirun next to sys.executable or on PATH")(fn)
    fn = pytest.mark.skipif(_inside_mpi(), reason="starts its own mpirun: run it from a serial pytest")(fn)
    return pytest.mark.mpi(fn)


def env(**extra) -> dict:
    e = dict(os.environ)
    for k in ("EPM_MPI", "PMI_RANK", "PMI_SIZE", "PMI_FD", "PMIX_RANK", "OMPI_COMM_WORLD_SIZE",
              "OMPI_COMM_WORLD_RANK", "MPI_LOCALNRANKS", "MPI_LOCALRANKID"):
        e.pop(k, None)
    pp = e.get("PYTHONPATH", "")
    e["PYTHONPATH"] = str(REPO) + (os.pathsep + pp if pp else "")
    e.update({k: str(v) for k, v in extra.items()})
    return e


def command(args, n: int | None = None, module: bool = True) -> list[str]:
    """``python -m epm_mpi ARGS`` (n None: no launcher) or ``mpirun -n N python -m epm_mpi ARGS``."""
    base = [PY, "-m", "epm_mpi"] if module else [PY]
    cmd = base + [str(a) for a in args]
    if n is not None:
        if MPIRUN is None:
            raise RuntimeError("no mpirun found")
        cmd = [MPIRUN, "-n", str(n)] + cmd
    return cmd


def run(args, n: int | None = None, cwd=None, timeout: float = 300, module: bool = True, **envx):
    return subprocess.run(command(args, n, module), cwd=cwd, env=env(**envx), capture_output=True, text=True,
                          timeout=timeout)


def start(args, n: int | None = None, cwd=None, **envx) -> subprocess.Popen:
    """Start in its own session so the whole process group (mpirun and its ranks) can be signalled."""
    return subprocess.Popen(command(args, n), cwd=cwd, env=env(**envx), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def kill_group(p: subprocess.Popen, sig=signal.SIGKILL) -> None:
    """Signal the launcher's process group and every MPI rank below it (ranks may sit in sessions of their own)."""
    ranks = list(rank_pids(p.pid).values()) if p.poll() is None else []
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass
    for pid in ranks:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass


def wait_for(pred, timeout: float, what: str, proc: subprocess.Popen | None = None, poll: float = 0.02):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"process ended (rc {proc.returncode}) before {what}:\n{err}")
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def write_scene(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def compare_results(a: dict, b: dict, ignore_wall: bool = True) -> list[str]:
    """Names of arrays that differ bitwise between two read_results() dicts (wall times excluded)."""
    bad = []
    for grp in ("realisations", "merged", "edges"):
        ka, kb = set(a[grp]), set(b[grp])
        if ka != kb:
            bad.append(f"{grp}: names differ {sorted(ka ^ kb)}")
        for k in sorted(ka & kb):
            x, y = np.array(a[grp][k]), np.array(b[grp][k])
            if ignore_wall and k == "wall_time":
                continue
            if ignore_wall and k == "totals":
                x, y = x[..., :2], y[..., :2]  # column 2 is wall seconds
            if x.shape != y.shape or x.dtype != y.dtype or not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
                bad.append(f"{grp}/{k}")
    for k in set(a["ragged"]) | set(b["ragged"]):
        ra, rb = a["ragged"].get(k), b["ragged"].get(k)
        if ra is None or rb is None or len(ra) != len(rb) or not all(np.array_equal(x, y) for x, y in zip(ra, rb)):
            bad.append(f"ragged/{k}")
    return bad


def _children() -> dict:
    kids = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            kids.setdefault(ppid, []).append(int(d.name))
    return kids


def rank_pids(launcher_pid: int) -> dict:
    """{MPI rank: pid} of the epm_mpi processes descending from ``launcher_pid`` (Linux /proc).

    (The hydra proxy puts every rank in a session of its own, so process groups do not find them.)"""
    kids, out, todo = _children(), {}, [launcher_pid]
    while todo:
        pid = todo.pop()
        todo.extend(kids.get(pid, []))
        d = Path("/proc") / str(pid)
        try:
            if b"epm_mpi" not in (d / "cmdline").read_bytes():
                continue
            envs = dict(kv.split(b"=", 1) for kv in (d / "environ").read_bytes().split(b"\0") if b"=" in kv)
        except (OSError, ValueError):
            continue
        rank = envs.get(b"PMI_RANK") or envs.get(b"OMPI_COMM_WORLD_RANK")
        if rank is not None:
            out[int(rank)] = pid
    return out
