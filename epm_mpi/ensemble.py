"""The ensemble: independent realisations of one scene spread over MPI ranks.

Parallelism is injected, emcee-style: :func:`run_ensemble` takes a
communicator object (:class:`SerialComm` or :class:`MPIComm`, made by
:func:`get_comm`) and the engine, the protocols and the observables never
import MPI. mpi4py is imported only by :class:`MPIComm`, i.e. only when the
process was started by an MPI launcher (or ``EPM_MPI=1``), so the package
works on machines without MPI.

Realisation ``i`` is fully determined by ``(scene, i)`` -- its random stream
is ``SeedSequence(run.seed, spawn_key=(i,))`` -- so the distribution of
indices over ranks (``round_robin`` or ``block``) changes nothing in the
results: ``-n 1`` and ``-n 2`` give bitwise identical arrays (wall times
aside). A run computes the indices ``scene.realisation_indices``
(``run.first_realisation`` onwards), so an ensemble split over several jobs
and merged (``epm_mpi.merge``) equals the one run of all its indices.

While it runs, each rank

* advances its realisations chunk by chunk (``engine.chunk_events`` events);
  between chunks it reports progress to the root rank, services signals and
  checkpoints;
* saves the state of its unfinished realisation every ``checkpoint_interval``
  seconds of wall time and on SIGUSR1 (then goes on) or SIGTERM/SIGINT (then
  tells every other rank to checkpoint and stop too, and raises
  :class:`Interrupted`);
* saves each finished realisation's observables to the checkpoint, so a
  restart (on any number of ranks) skips it.

An exception on any rank is logged with its rank and realisation and ends the
whole MPI job (``MPI_Abort``) instead of leaving the other ranks waiting.
"""
from __future__ import annotations

import logging
import os
import signal
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from . import branching
from .protocols import Realisation
from .scene import Scene, SceneError

log = logging.getLogger("epm_mpi")

#: Environment variables set by common MPI launchers (MPICH/hydra, Open MPI, PMIx, Slurm's PMI2).
LAUNCHER_ENV = ("PMI_RANK", "PMI_SIZE", "PMIX_RANK", "OMPI_COMM_WORLD_SIZE", "OMPI_COMM_WORLD_RANK",
                "MPI_LOCALNRANKS", "I_MPI_RANK")
DISTRIBUTIONS = ("round_robin", "block")

_TAG_PROGRESS, _TAG_STOP, _TAG_GO = 11, 12, 13


class Interrupted(Exception):
    """The run was stopped by a signal after its state was checkpointed. How to resume is the entry point's
    to say (`run --restart`; `campaign run` again), so the message says only what stopped and where it is."""

    def __init__(self, signum: int, checkpoint: str | None):
        self.signum = signum
        self.checkpoint = checkpoint
        name = signal.Signals(signum).name if signum else "a stop request"
        where = f"; checkpoint in {checkpoint}" if checkpoint else ""
        super().__init__(f"stopped by {name}{where}")


class SetupError(ValueError):
    """The output or checkpoint location cannot be used (found before any work starts)."""


class WriteError(OSError):
    """Writing the results file failed (disk full, I/O error) after the run; the checkpoint is kept."""

    def __init__(self, message: str, errno_: int | None = None):
        super().__init__(message)
        self.errno_ = errno_

    def __str__(self):
        return self.args[0]


# ---------------------------------------------------------------- communicators
class SerialComm:
    """One process, no MPI: the same interface as :class:`MPIComm`."""

    rank = 0
    size = 1
    is_mpi = False
    raw = None

    def bcast(self, obj, root=0):
        return obj

    def gather(self, obj, root=0):
        return [obj]

    def allgather(self, obj):
        return [obj]

    def allreduce_max(self, value):
        return value

    def barrier(self):
        pass

    def post(self, dest, tag, obj):
        raise RuntimeError("SerialComm has no other rank to send to")

    def poll(self):
        return []

    def flush(self):
        pass

    def abort(self, code=1):
        sys.stderr.flush()
        os._exit(code)


#: Longest sleep between two tests of a pending collective (seconds): see MPIComm._arrive.
IDLE_POLL_MAX = 0.02


class MPIComm:
    """A thin wrapper over an mpi4py communicator (a private duplicate of ``COMM_WORLD`` by default)."""

    is_mpi = True

    def __init__(self, comm=None):
        from mpi4py import MPI  # lazy: only here does the package touch MPI
        self.MPI = MPI
        self.raw = (comm or MPI.COMM_WORLD).Dup()
        self.rank = self.raw.Get_rank()
        self.size = self.raw.Get_size()
        self._pending = []

    def _arrive(self):
        """Wait until every rank has reached this collective without holding a core: MPICH's (and Open MPI's)
        blocking collectives poll at full speed, so a rank done with its share of an unbalanced ensemble (or
        waiting out another rank's equilibration) burned a core a running rank could use. An Ibarrier tested
        with a growing sleep (to 20 ms) costs that much latency per collective; they come once per run."""
        req = self.raw.Ibarrier()
        delay = 1e-4
        while not req.Test():
            time.sleep(delay)
            delay = min(2 * delay, IDLE_POLL_MAX)

    def bcast(self, obj, root=0):
        self._arrive()
        return self.raw.bcast(obj, root=root)

    def gather(self, obj, root=0):
        self._arrive()
        return self.raw.gather(obj, root=root)

    def allgather(self, obj):
        self._arrive()
        return self.raw.allgather(obj)

    def allreduce_max(self, value):
        self._arrive()
        return self.raw.allreduce(value, op=self.MPI.MAX)

    def barrier(self):
        self._arrive()

    def post(self, dest, tag, obj):
        """Non-blocking point-to-point message (small objects: progress and control)."""
        self._pending.append(self.raw.isend(obj, dest=dest, tag=tag))
        self._pending = [r for r in self._pending if not r.Test()]

    def poll(self):
        """Every message waiting for this rank, as (source, tag, object)."""
        out = []
        st = self.MPI.Status()
        while self.raw.iprobe(source=self.MPI.ANY_SOURCE, tag=self.MPI.ANY_TAG, status=st):
            src, tag = st.Get_source(), st.Get_tag()
            out.append((src, tag, self.raw.recv(source=src, tag=tag)))
        return out

    def flush(self):
        for r in self._pending:
            r.Wait()
        self._pending = []

    def abort(self, code=1):
        sys.stderr.flush()
        sys.stdout.flush()
        self.raw.Abort(code)


def launched_by_mpi() -> bool:
    """Whether this process looks like an MPI rank (launcher environment, or EPM_MPI=1)."""
    flag = os.environ.get("EPM_MPI", "").strip().lower()
    if flag in ("0", "no", "false", "off"):
        return False
    if flag in ("1", "yes", "true", "on"):
        return True
    return any(k in os.environ for k in LAUNCHER_ENV)


def get_comm(mode: str = "auto"):
    """``auto``: MPI when started by an MPI launcher, else serial; ``mpi``; ``serial``."""
    if mode == "serial" or (mode == "auto" and not launched_by_mpi()):
        return SerialComm()
    try:
        comm = MPIComm()
    except ImportError as exc:
        if mode == "mpi" or _launcher_size() > 1:
            raise RuntimeError(f"this process was started by an MPI launcher but mpi4py cannot be imported "
                               f"({exc}); install mpi4py built for this MPI") from None
        return SerialComm()
    return comm


def _launcher_size() -> int:
    for k in ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MPI_LOCALNRANKS"):
        try:
            return int(os.environ[k])
        except (KeyError, ValueError):
            pass
    return 1


def assign(n: int, size: int, rank: int, how: str = "round_robin", first: int = 0) -> list[int]:
    """Realisation indices owned by ``rank`` of ``size`` among ``first .. first + n - 1``.

    round_robin: the k-th index of the range goes to rank k % size; block: contiguous runs."""
    if how == "round_robin":
        return list(range(first + rank, first + n, size))
    if how == "block":
        q, r = divmod(n, size)
        lo = first + rank * q + min(rank, r)
        return list(range(lo, lo + q + (rank < r)))
    raise ValueError(f"distribution {how!r}: one of {', '.join(DISTRIBUTIONS)}")


# ---------------------------------------------------------------- signals
class _Signals:
    """Record SIGTERM/SIGINT (stop) and SIGUSR1 (checkpoint) for the chunk loop to act on."""

    STOP = tuple(s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGINT", None)) if s)
    SAVE = tuple(s for s in (getattr(signal, "SIGUSR1", None),) if s)

    def __init__(self):
        self.stop = 0
        self.save = False
        self._old = {}

    def _handler(self, signum, frame):
        if signum in self.STOP:
            self.stop = signum
        else:
            self.save = True

    def install(self):
        try:
            for s in self.STOP + self.SAVE:
                self._old[s] = signal.signal(s, self._handler)
        except ValueError:  # not the main thread: no signal handling
            self._old = {}
        return self

    def restore(self):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}


# ---------------------------------------------------------------- the run
def duration(seconds: float) -> str:
    """A time left in the unit a reader plans with (s, min, h, days, years)."""
    for unit, size, limit in (("s", 1, 120), ("min", 60, 120 * 60), ("h", 3600, 72 * 3600),
                              ("days", 86400, 730 * 86400)):
        if seconds < limit:
            return f"{seconds / size:.0f} {unit}"
    years = seconds / (365.25 * 86400)
    return f"{years:.0f} years" if years < 1e4 else f"{years:.1e} years"


class _Progress:
    """Root-side view of every rank's progress, shown with tqdm when wanted."""

    def __init__(self, scene: Scene, comm, show: bool, log_every: float = 0.0):
        self.n = scene.run.realisations
        self.per = scene.run.warmup_strain + scene.run.strain
        self.ranks = {r: (0, 0.0) for r in range(comm.size)}
        self.bar = None
        self.log_every = log_every
        self.t0 = self.last_log = time.monotonic()
        # The rate is measured from the moment every working rank has reported progress, i.e. after
        # its first chunk: that chunk carries the JIT compile (tens of seconds) and any realisations
        # loaded from a checkpoint, and a rate that includes them gives absurd estimates.
        self.working = min(self.n, comm.size)
        self.base = None  # (time, summed fraction) once every working rank has reported
        if show:
            from tqdm import tqdm
            try:
                cols = os.get_terminal_size(sys.stderr.fileno()).columns
            except OSError:
                cols = 0
            # a pty may report a 0 x 0 window, in which tqdm draws nothing
            width = {"dynamic_ncols": True} if cols > 0 else {"ncols": 100, "nrows": 24}
            self.bar = tqdm(total=self.n, unit="real", desc="realisations", file=sys.stderr, **width,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix} [{elapsed}]")

    def update(self, rank, done, frac):
        self.ranks[rank] = (done, frac)
        d = sum(v[0] for v in self.ranks.values())
        f = sum(v[1] for v in self.ranks.values())
        now = time.monotonic()
        if self.base is None and sum(v[1] > 0 for v in self.ranks.values()) >= self.working:
            self.base = (now, f)
        if self.bar is None and self.log_every > 0 and now - self.last_log >= self.log_every:
            self.last_log = now
            el = now - self.t0
            eta = self.time_left(now, f)
            eta = f" (about {duration(eta)} left)" if eta is not None else " (estimating the time left)"
            log.info("progress: %d/%d realisations done, strain %.4g/%.4g, %.0f s%s", d, self.n,
                     f * self.per, self.n * self.per, el, eta)
        if self.bar is not None:
            # tqdm's own {remaining} would use the rate since the start, compile included
            left = self.time_left(now, f)
            left = f"about {duration(left)} left" if left is not None else "estimating the time left"
            self.bar.n = round(f, 3)
            self.bar.set_postfix_str(f"{d}/{self.n} done, strain {f * self.per:.4g}/{self.n * self.per:.4g}, "
                                     f"{left}", refresh=False)
            self.bar.refresh()

    def time_left(self, now, f):
        """Seconds left from the rate since the baseline, or None while there is no measured rate yet."""
        if self.base is None:
            return None
        t, f0 = self.base
        if now <= t or f <= f0:
            return None
        return (now - t) * (self.n - f) / (f - f0)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run_ensemble(scene: Scene, comm=None, *, distribute: str = "round_robin", checkpoint=None,
                 checkpoint_interval: float = 0.0, progress: bool = False, abort_on_error: bool = True,
                 report_interval: float = 0.5, log_interval: float = 0.0, branch=None) -> dict:
    """Run this rank's share of the realisations; return ``{index: observables dict}`` for them.

    ``checkpoint``: a :class:`epm_mpi.restart.Checkpoint` (or None). Finished
    realisations found in it are loaded, unfinished ones resumed from their
    saved state. ``checkpoint_interval`` (seconds, 0 = only on signals).
    ``progress``: show a tqdm bar on the root rank; otherwise, with ``log_interval`` > 0,
    the root logs a progress line (INFO) every ``log_interval`` seconds. Raises
    :class:`Interrupted` on every rank after a SIGTERM/SIGINT on any rank. ``branch``: the
    :class:`epm_mpi.branching.Branch` every realisation starts from (``run.branch_from``; loaded here when
    not given).
    """
    comm = comm or SerialComm()
    if branch is None:
        branch = branching.load(scene)
    sig = _Signals().install()
    where: dict = {}
    try:
        return _run(scene, comm, distribute, checkpoint, checkpoint_interval, progress, report_interval, sig,
                    log_interval, where, branch)
    except Interrupted:
        raise
    except BaseException as exc:
        if abort_on_error and comm.size > 1:
            at = f" in realisation {where['index']}" if "index" in where else ""
            log.critical("rank %d of %d failed%s, aborting the whole job: %s: %s\n%s", comm.rank, comm.size, at,
                         type(exc).__name__, exc, traceback.format_exc())
            comm.abort(1)
        raise
    finally:
        sig.restore()


def _run(scene, comm, distribute, ckpt, interval, show, report_interval, sig, log_interval, where, branch):
    mine = assign(scene.run.realisations, comm.size, comm.rank, distribute, scene.run.first_realisation)
    root = comm.rank == 0
    bar = _Progress(scene, comm, show, log_interval) if root else None
    results: dict = {}
    state = {"frac_done": 0.0, "current": None, "last_save": time.monotonic(), "last_report": 0.0,
             "stopped": 0}

    def handle_messages():
        for src, tag, obj in comm.poll():
            if tag == _TAG_STOP:
                state["stopped"] = state["stopped"] or obj or -1
            elif tag == _TAG_PROGRESS and root:
                bar.update(src, obj[0], obj[1])
                if obj[2]:
                    finals.add(src)

    def frac():
        cur = state["current"]
        return state["frac_done"] + (cur.progress if cur is not None else 0.0)

    def report(final=False):
        now = time.monotonic()
        if not final and now - state["last_report"] < report_interval:
            return
        state["last_report"] = now
        if root:
            bar.update(0, len(results), frac())
        else:
            comm.post(0, _TAG_PROGRESS, (len(results), frac(), final))

    def save_current(reason):
        cur = state["current"]
        if ckpt is not None and cur is not None and not cur.done:
            ckpt.save_state(cur.index, cur.get_state())
            log.info("rank %d: checkpointed realisation %d (%s)", comm.rank, cur.index, reason)
        state["last_save"] = time.monotonic()

    def stop_everyone(signum):
        save_current(signal.Signals(signum).name if signum > 0 else "stop request from another rank")
        for r in range(comm.size):
            if r != comm.rank:
                comm.post(r, _TAG_STOP, signum)
        comm.flush()
        if bar is not None:
            bar.close()
        raise Interrupted(max(signum, 0), str(ckpt.dir) if ckpt is not None else None)

    def tick():
        if comm.size > 1:
            handle_messages()
        if sig.stop or state["stopped"]:
            stop_everyone(sig.stop or state["stopped"])
        if sig.save:
            sig.save = False
            save_current("SIGUSR1")
        elif interval > 0 and time.monotonic() - state["last_save"] >= interval:
            save_current("interval")
        report()

    finals: set = set()
    for i in mine:
        where["index"] = i
        done = ckpt.load_done(i) if ckpt is not None else None
        if done is not None:
            results[i] = done
            state["frac_done"] += 1.0
            tick()
            continue
        saved = ckpt.load_state(i) if ckpt is not None else None
        if saved is not None:
            try:
                real = Realisation.from_state(scene, i, saved)
            except (KeyError, ValueError, TypeError, IndexError) as exc:
                from .restart import CheckpointError
                raise CheckpointError(f"{ckpt.dir}: the saved state of realisation {i} cannot be restored "
                                      f"(damaged or foreign: {type(exc).__name__}: {exc})") from None
            log.info("rank %d: resuming realisation %d at strain %.4g", comm.rank, i, real.strain)
        else:
            real = Realisation(scene, i, branch=branch)
        state["current"] = real
        while not real.advance():
            tick()
        state["current"] = None
        results[i] = real.obs.to_dict()
        state["frac_done"] += 1.0
        if ckpt is not None:
            ckpt.save_done(i, results[i])
        tick()

    where.pop("index", None)
    # this rank's work is done: report it and wait for the others (still answering stop requests)
    if comm.size > 1:
        if root:
            finals.add(0)
            bar.update(0, len(results), frac())
            while len(finals) < comm.size:
                tick()
                time.sleep(0.02)
            for r in range(1, comm.size):
                comm.post(r, _TAG_GO, None)
            comm.flush()
        else:
            # Everything of this rank is saved: a signal now only asks the root to stop the job; the
            # root decides (it may already have sent GO, and then everybody goes on to write the file).
            report(final=True)
            go, asked = False, False
            while True:
                for src, tag, obj in comm.poll():
                    if tag == _TAG_STOP:
                        state["stopped"] = state["stopped"] or obj or -1
                    elif tag == _TAG_GO:
                        go = True
                if go:
                    break
                if state["stopped"]:
                    comm.flush()
                    raise Interrupted(max(state["stopped"], 0), str(ckpt.dir) if ckpt is not None else None)
                if sig.stop and not asked:
                    comm.post(0, _TAG_STOP, sig.stop)
                    asked = True
                time.sleep(0.02)
            comm.flush()
    if bar is not None:
        bar.update(0, len(results), frac())
        bar.close()
    return results


def gather_results(comm, local: dict):
    """Gather every rank's ``{index: dict}`` on the root: (indices, dicts) in index order there, None elsewhere."""
    parts = comm.gather(local, root=0)
    if comm.rank != 0:
        return None
    allres = {}
    for p in parts:
        allres.update(p)
    idx = sorted(allres)
    return idx, [allres[i] for i in idx]


def run_to_file(scene: Scene, output, comm=None, *, overwrite: bool = False, restart: bool = False,
                checkpoint_interval: float = 300.0, checkpoint_dir=None, distribute: str = "round_robin",
                progress: bool = False, log_interval: float = 0.0, collective: str = "auto",
                meta: dict | None = None) -> Path | None:
    """Run the ensemble and write ``output`` atomically (temporary name, then rename).

    Every rank calls this. The pre-flight checks (output exists without
    ``overwrite``, checkpoint present without ``restart``, checkpoint of
    another scene) happen before any work and raise ``FileExistsError`` /
    :class:`epm_mpi.restart.CheckpointError` on every rank alike.
    ``collective``: ``auto`` writes with the mpio driver when h5py has MPI
    and there is more than one rank; ``never`` always gathers to the root.
    Returns the output path on the root rank, None elsewhere.
    """
    from .restart import Checkpoint, CheckpointError, default_dir
    from . import store
    comm = comm or SerialComm()
    out = Path(output)
    ckdir = Path(checkpoint_dir) if checkpoint_dir else default_dir(out)
    t0 = time.time()

    # --- pre-flight on the root, verdict shared with every rank ---
    verdict, branch = None, None
    if comm.rank == 0:
        try:
            branch = branching.load(scene)
            verdict = ("ok", _preflight(scene, out, ckdir, overwrite, restart, branch))
        except (FileExistsError, CheckpointError, SetupError) as exc:
            verdict = (type(exc).__name__, str(exc))
        except SceneError as exc:  # run.branch_from: bad input, named
            verdict = ("SetupError", str(exc))
        except OSError as exc:
            verdict = ("SetupError", str(exc))
        except Exception as exc:  # noqa: BLE001 - every rank must learn of it, or they would wait for ever
            verdict = ("RuntimeError", f"{type(exc).__name__}: {exc}")
    verdict = comm.bcast(verdict, root=0)
    if verdict[0] != "ok":
        kind = {"FileExistsError": FileExistsError, "CheckpointError": CheckpointError,
                "SetupError": SetupError}.get(verdict[0], RuntimeError)
        raise kind(verdict[1])
    ckpt = Checkpoint(ckdir, scene)
    idle = comm.size - scene.run.realisations
    if comm.rank == 0 and idle > 0:  # realisations, not sites, are spread over ranks
        log.warning("%d of the %d ranks idle: %d realisation%s, one rank each at most (ask for at most %d ranks, "
                    "or more realisations)", idle, comm.size, scene.run.realisations,
                    "s" if scene.run.realisations != 1 else "", scene.run.realisations)
    if comm.rank == 0 and verdict[1]:
        log.info("resuming from %s: %s", ckdir, verdict[1])
    if comm.rank == 0:
        from . import jit
        jit.announce(log)
    if scene.run.branch_from:
        branch = comm.bcast(branch, root=0)

    local = run_ensemble(scene, comm, distribute=distribute, checkpoint=ckpt,
                         checkpoint_interval=checkpoint_interval, progress=progress, log_interval=log_interval,
                         branch=branch)
    meta = dict(meta or {})
    if branch is not None:
        meta.update(branch.provenance())
    meta.update(n_ranks=comm.size, distribute=distribute, run_wall_time=None)
    tmp = comm.bcast(str(out.with_name(f".{out.name}.tmp-{os.getpid()}")) if comm.rank == 0 else None, root=0)
    replaced = False
    try:
        use_mpio = (collective == "auto" and comm.is_mpi and comm.size > 1 and store.has_mpio())
        if use_mpio:
            meta["run_wall_time"] = comm.allreduce_max(time.time() - t0)
            meta["writer"] = "mpio"
            store.write_results_collective(comm.raw, tmp, scene, local, meta)
        else:
            gathered = gather_results(comm, local)
            if comm.rank == 0:
                meta["run_wall_time"] = time.time() - t0
                meta["writer"] = "serial"
                store.write_results(tmp, scene, gathered[1], gathered[0], meta)
        clash = None
        if comm.rank == 0:
            if out.exists() and not overwrite:
                clash = f"{out} appeared during the run; results left in {tmp}, checkpoint kept in {ckdir}"
            else:
                os.replace(tmp, out)
                replaced = True
                Checkpoint.discard(ckdir)
    except BaseException as exc:
        if replaced:  # the results file is complete; only the clean-up of the checkpoint failed
            raise
        try:
            os.unlink(tmp)  # never leave a half-written file behind (the final name was never touched)
        except OSError:
            pass
        if isinstance(exc, OSError):
            why = exc.strerror or str(exc)
            exc = WriteError(f"writing {out} failed: {why}"
                             + (f" ({exc.filename})" if getattr(exc, "filename", None) else "")
                             + f"; nothing was written under {out} (a previous file of that name is untouched); "
                               f"the finished realisations are kept in the checkpoint {ckdir}: free space (or fix "
                               f"the location) and run again with --restart to write the file without recomputing",
                             exc.errno)
        if comm.size > 1:
            log.critical("rank %d: %s: %s\n%s", comm.rank, type(exc).__name__, exc, traceback.format_exc())
            comm.abort(1)
        if isinstance(exc, WriteError):
            raise exc from None
        raise
    clash = comm.bcast(clash, root=0)  # also keeps every rank until the file is in place
    if clash:
        raise FileExistsError(clash)
    if comm.rank == 0:  # said here, so that campaign runs and job scripts say it too
        for w in store.file_measurement_warnings(out):
            log.warning("%s: %s", out, w)
    return out if comm.rank == 0 else None


def _usable_dir(d: Path, what: str) -> None:
    """SetupError unless ``d`` is an existing, writable directory."""
    if not d.exists():
        raise SetupError(f"{d}: directory does not exist ({what})")
    if not d.is_dir():
        raise SetupError(f"{d}: is not a directory ({what})")
    if not os.access(d, os.W_OK | os.X_OK):
        raise SetupError(f"{d}: directory is not writable ({what})")


def _preflight(scene, out: Path, ckdir: Path, overwrite: bool, restart: bool, branch=None) -> str:
    from .restart import Checkpoint, CheckpointError
    if out.is_dir():
        raise FileExistsError(f"{out} is a directory, not a results file name")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it (it is left untouched)")
    _usable_dir(out.parent, f"output directory of {out}")
    if not ckdir.exists():  # it will be created with its parents: the nearest existing ancestor must do
        anc = ckdir.parent
        while not anc.exists() and anc != anc.parent:
            anc = anc.parent
        _usable_dir(anc, f"checkpoint location of {ckdir}")
    if Checkpoint.exists(ckdir):
        if restart:
            ck = Checkpoint.resume(ckdir, scene, branch_digest=branch.digest if branch is not None else None)
            st = ck.status()
            return f"{len(st['done'])} realisations done, {len(st['partial'])} partial"
        if not overwrite:
            raise FileExistsError(f"checkpoint {ckdir} exists from an unfinished run: resume it with --restart, "
                                  f"or discard it with --overwrite")
    elif ckdir.exists() and not (ckdir.is_dir() and not any(ckdir.iterdir())):
        raise CheckpointError(f"{ckdir}: exists but is not an epm_mpi checkpoint (no info.json); "
                                 + ("cannot resume from it; " if restart else "")
                                 + "it is left untouched: move it away or give --checkpoint-dir")
    elif restart:
        log.warning("--restart: no checkpoint in %s, starting from scratch", ckdir)
    Checkpoint.create(ckdir, scene, branch_digest=branch.digest if branch is not None else None)
    return ""
