"""Command line: ``python -m epm_mpi [run|summary|scene|fit|plot|bench] ...`` (also ``mpirun -n N python -m epm_mpi ...``).

Exit codes: 0 success; 1 the run failed (an engine error, a crashed rank);
2 bad input (scene, options, existing output, unreadable results file);
3 stopped by SIGTERM/SIGINT after checkpointing (resume with ``--restart``).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import tomllib
from importlib import resources
from pathlib import Path

from . import scene as _scene

DEFAULT_OUTPUT = "epm_results.h5"
EXIT_OK, EXIT_FAIL, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 3
COMMANDS = ("run", "summary", "scene", "fit", "plot", "bench")

log = logging.getLogger("epm_mpi")


def default_scene_text() -> str:
    """The TOML text of the embedded default scene (package data epm_mpi/scenes/default.toml)."""
    return resources.files("epm_mpi").joinpath("scenes/default.toml").read_text()


def load(scene_path: str | None, overrides) -> _scene.Scene:
    """SCENE.toml (or the embedded default scene) plus ``--set`` overrides; SceneError on bad input."""
    if scene_path is None:
        return _scene.scene_from_dict(tomllib.loads(default_scene_text()), list(overrides))
    return _scene.load_scene(scene_path, list(overrides))


def _fmt(v) -> str:
    if isinstance(v, (list, tuple)):
        return ",".join(map(str, v)) if v else "(empty)"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return repr(v) if isinstance(v, str) else str(v)


def settings_help() -> str:
    base = tomllib.loads(default_scene_text())
    lines = ["settings (--set section.key=value; 'default' is the built-in value, [default scene: ...] where",
             "the embedded default scene run without SCENE.toml differs):", ""]
    for sec, key, default, _typ, doc, choices in _scene.settings():
        extra = ""
        if sec in base and key in base[sec] and base[sec][key] != default:
            extra = f"  [default scene: {_fmt(base[sec][key])}]"
        lines.append(f"  {sec}.{key} = {_fmt(default)}{extra}")
        lines.append(f"      {doc}" + (f" (one of {', '.join(map(str, choices))})" if choices else ""))
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(
        prog="python -m epm_mpi", formatter_class=fmt,
        description="Ensembles of elasto-plastic models of the yielding transition, over MPI ranks.\n\n"
                    "  python -m epm_mpi                      run the default scene -> epm_results.h5\n"
                    "  mpirun -n 2 python -m epm_mpi run SCENE.toml --set run.realisations=8 -o out.h5\n"
                    "  python -m epm_mpi summary out.h5 [--json]\n"
                    "  python -m epm_mpi scene [SCENE.toml] [--set ...]   print the resolved scene as TOML\n"
                    "  python -m epm_mpi fit L32.h5 L64.h5 ... | plot ... -o DIR   exponents, figures "
                    "(`fit --help`)\n"
                    "  python -m epm_mpi bench [...]          engine benchmarks (`bench --help`)\n\n"
                    "exit codes: 0 ok, 1 run failed, 2 bad input, 3 stopped by a signal (checkpointed)",
        epilog=settings_help())
    from . import __version__
    p.add_argument("--version", action="version", version=f"epm_mpi {__version__}")
    sub = p.add_subparsers(dest="command")
    r = sub.add_parser("run", help="run a scene and write an HDF5 results file", formatter_class=fmt,
                       epilog=settings_help())
    _scene_args(r)
    r.add_argument("-o", "--output", default=DEFAULT_OUTPUT, help=f"results file (default {DEFAULT_OUTPUT})")
    r.add_argument("--overwrite", action="store_true",
                   help="replace an existing results file (and discard a leftover checkpoint)")
    r.add_argument("--restart", action="store_true",
                   help="resume from the checkpoint of an interrupted run of the same scene")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress bar, warnings only")
    r.add_argument("--progress", action="store_true",
                   help="draw the progress bar even when stderr is not a terminal (under mpirun the ranks' "
                        "output goes through pipes, so a terminal cannot be detected)")
    r.add_argument("--log-interval", type=_nonneg, default=30.0, metavar="SECONDS",
                   help="without a progress bar, log a progress line every SECONDS (0: never; default 30)")
    r.add_argument("--checkpoint-interval", type=_nonneg, default=300.0, metavar="SECONDS",
                   help="wall-clock seconds between checkpoints of unfinished realisations (0: only on "
                        "SIGTERM/SIGINT/SIGUSR1; default 300)")
    r.add_argument("--checkpoint-dir", default=None, metavar="DIR",
                   help="checkpoint directory (default OUTPUT.checkpoint next to the output)")
    r.add_argument("--distribute", choices=("round_robin", "block"), default="round_robin",
                   help="how realisation indices are dealt to ranks (results do not depend on it)")
    r.add_argument("--no-mpio", action="store_true",
                   help="always gather to the root rank for writing, even if h5py has MPI")
    for name, what in (("fit", "critical exponents with bootstrap errors (see `fit --help`)"),
                       ("plot", "figures from results files (see `plot --help`)"),
                       ("bench", "engine benchmarks (see `bench --help`)")):
        sub.add_parser(name, help=what, add_help=False)
    s = sub.add_parser("summary", help="summarise a results file", formatter_class=fmt)
    s.add_argument("results", help="results file written by `run`")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    c = sub.add_parser("scene", help="print the resolved scene (TOML) and exit", formatter_class=fmt,
                       epilog=settings_help())
    _scene_args(c)
    return p


def _scene_args(p):
    p.add_argument("scene", nargs="?", default=None, metavar="SCENE.toml",
                   help="scene file (default: the embedded default scene)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", dest="overrides",
                   help="override one setting (repeatable)")


def _nonneg(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a number of seconds >= 0")
    return v


def _setup_logging(rank: int, size: int, quiet: bool):
    level = logging.WARNING if (quiet or rank != 0) else logging.INFO
    prefix = f"epm_mpi[{rank}/{size}]" if size > 1 else "epm_mpi"
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter(f"{prefix} %(levelname)s: %(message)s"))
    log.handlers[:] = [h]
    log.setLevel(level)
    log.propagate = False


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0] not in COMMANDS and argv[0] not in ("-h", "--help", "--version")):
        argv = ["run"] + argv
    if argv[0] in ("fit", "plot"):
        from .analysis import main as amain
        return (amain.fit_main if argv[0] == "fit" else amain.plot_main)(argv[1:])
    if argv[0] == "bench":
        return _bench(argv[1:])
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.command == "summary":
        return _summary(args)
    if args.command == "scene":
        try:
            sc = load(args.scene, args.overrides)
        except _scene.SceneError as exc:
            print(f"epm_mpi: error: {exc}", file=sys.stderr)
            return EXIT_INPUT
        sys.stdout.write(sc.to_toml())
        return EXIT_OK
    return _run(args)


def _run(args) -> int:
    from . import ensemble
    from .restart import CheckpointError
    try:
        comm = ensemble.get_comm()
    except RuntimeError as exc:
        print(f"epm_mpi: error: {exc}", file=sys.stderr)
        return EXIT_FAIL
    root = comm.rank == 0
    _setup_logging(comm.rank, comm.size, args.quiet)

    def fail(msg, code):
        if root:
            print(f"epm_mpi: error: {msg}", file=sys.stderr)
        return code

    try:
        scene = load(args.scene, args.overrides)
    except _scene.SceneError as exc:
        return fail(exc, EXIT_INPUT)
    show = root and not args.quiet and (args.progress or sys.stderr.isatty())
    if root:
        log.info("scene %s: %dD %s, %s, L=%d, %d realisations on %d rank%s -> %s",
                 args.scene or "(default)", scene.lattice.d, scene.model.kernel, scene.protocol.kind,
                 scene.lattice.L, scene.run.realisations, comm.size, "s" if comm.size > 1 else "", args.output)
    try:
        out = ensemble.run_to_file(scene, args.output, comm, overwrite=args.overwrite, restart=args.restart,
                                   checkpoint_interval=args.checkpoint_interval,
                                   checkpoint_dir=args.checkpoint_dir, distribute=args.distribute,
                                   progress=show, log_interval=0.0 if args.quiet else args.log_interval,
                                   collective="never" if args.no_mpio else "auto",
                                   meta={"scene_source": args.scene or "default"})
    except (FileExistsError, CheckpointError, ensemble.SetupError) as exc:
        return fail(exc, EXIT_INPUT)
    except ensemble.Interrupted as exc:
        return fail(exc, EXIT_INTERRUPTED)
    except ensemble.WriteError as exc:  # disk full / I/O error while writing: the checkpoint is kept
        return fail(exc, EXIT_FAIL)
    except Exception as exc:  # noqa: BLE001 - serial run: one clear line, traceback at debug level
        log.debug("traceback", exc_info=True)
        return fail(f"{type(exc).__name__}: {exc}", EXIT_FAIL)
    if root:
        log.info("wrote %s", out)
    return EXIT_OK


def _bench(argv) -> int:
    """``bench [args...]`` -> ``epm_mpi.bench.main(argv)``, imported only now (it may pull in heavy modules)."""
    import importlib
    try:
        bench = importlib.import_module(f"{__package__}.bench")
    except ModuleNotFoundError as exc:
        if exc.name != f"{__package__}.bench":
            raise
        print("epm_mpi: error: the bench command is not available in this installation (no epm_mpi.bench)",
              file=sys.stderr)
        return EXIT_FAIL
    return int(bench.main(list(argv)) or 0)


def stationarity_warnings(res: dict) -> list[str]:
    """The stationarity warnings of a results dict (epm_mpi.analysis.stationarity), never fatal for summary."""
    try:
        from .analysis.stationarity import stationarity_warnings as check
        return [str(w) for w in check(res)]
    except Exception as exc:  # noqa: BLE001 - a summary must still be printed
        log.debug("stationarity check failed", exc_info=True)
        return [f"{res.get('path', '?')}: stationarity not checked ({type(exc).__name__}: {exc})"]


def _summary(args) -> int:
    from . import store
    try:
        res = store.read_results(args.results)
    except store.ResultsError as exc:
        print(f"epm_mpi: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    summ = store.summarize(res)
    summ["warnings"] = stationarity_warnings(res)
    text = json.dumps(summ, allow_nan=False) if args.json else format_summary(summ)
    try:
        print(text)
        sys.stdout.flush()
    except BrokenPipeError:  # e.g. `summary out.h5 --json | head`
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return EXIT_OK


def format_summary(s: dict) -> str:
    sc = s["scene"]
    lines = [f"scene: {sc['lattice']['d']}D {sc['model']['kernel']}, {sc['protocol']['kind']}, "
             f"L={sc['lattice']['L']}, seed={sc['run']['seed']}"]

    def row(name, v):
        if v is None:
            v = "-"
        elif isinstance(v, float):
            v = f"{v:.6g}"
        lines.append(f"  {name:<18} {v}")

    for k in ("n_realisations", "n_ranks", "events", "avalanches", "kicks", "loads", "strain", "time",
              "wall_time", "flowing", "sigma_mean", "sigma_std", "mean_increment", "sigma_onset_mean",
              "mean_S", "sigma_drift", "strain_rate", "strain_rate_std"):
        if k in s:
            row(k, s[k])
    if "strain_rate_of" in s:
        lines.append(f"  {'':<18} (recorded strain / recorded time of the {s['strain_rate_of']} flowing "
                     f"realisation{'s' if s['strain_rate_of'] != 1 else ''}; the std is over them)")
    for name in ("S_hist", "T_hist", "px"):
        if name in s:
            h = s[name]
            nz = [(e, d) for e, d in zip(h["edges"], h["density"]) if d > 0]
            if nz:
                lines.append(f"  {name:<18} {len(nz)} non-empty log bins from {nz[0][0]:.3g} to {nz[-1][0]:.3g} "
                             f"(underflow {h['underflow']}, overflow {h['overflow']})")
            else:
                lines.append(f"  {name:<18} empty")
    if "flow" in s:
        lines.append("  flow (window: sigma, rate)")
        for w, (a, b) in enumerate(zip(s["flow"]["sigma"], s["flow"]["rate"])):
            lines.append(f"    {w:3d}: {a if a is None else f'{a:.6g}'}  {b if b is None else f'{b:.6g}'}")
    for w in s.get("warnings", ()):
        lines.append(f"warning: {w}")
    return "\n".join(lines)
