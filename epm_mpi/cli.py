"""Command line: ``python -m epm_mpi [run|summary|merge|scene|fit|plot|bench|campaign] ...`` (also ``mpirun -n N python -m epm_mpi ...``).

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
COMMANDS = ("run", "equilibrate", "summary", "merge", "scene", "fit", "plot", "bench", "campaign")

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
                    "  python -m epm_mpi merge A.h5 B.h5 ... -o ALL.h5   one ensemble run in parts (indices set by "
                    "run.first_realisation)\n"
                    "  python -m epm_mpi scene [SCENE.toml] [--set ...]   print the resolved scene as TOML\n"
                    "  python -m epm_mpi fit L32.h5 L64.h5 ... | plot ... -o DIR   exponents, figures "
                    "(`fit --help`)\n"
                    "  python -m epm_mpi bench [...]          engine benchmarks (`bench --help`)\n"
                    "  python -m epm_mpi campaign plan|run|jobs|report|fit FILE.toml   sweeps over L and Sigma "
                    "(`campaign --help`)\n\n"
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
    _equilibrate_parser(sub, fmt)
    for name, what in (("fit", "critical exponents with bootstrap errors (see `fit --help`)"),
                       ("plot", "figures from results files (see `plot --help`)"),
                       ("bench", "engine benchmarks (see `bench --help`)"),
                       ("campaign", "plan, run, submit and fit a campaign of scenes (see `campaign --help`)")):
        sub.add_parser(name, help=what, add_help=False)
    s = sub.add_parser("summary", help="summarise a results file", formatter_class=fmt)
    s.add_argument("results", help="results file written by `run`")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    m = sub.add_parser("merge", formatter_class=fmt,
                       help="merge results files of one scene that hold disjoint realisation ranges",
                       description=_wrap("Merge results files of one ensemble run in parts (each with its own "
                                   "run.first_realisation) into the file one run of all those indices would "
                                   "have written: the same datasets, bit for bit, wall times and provenance "
                                   "aside. Extending an ensemble (indices 16..31 added to 0..15) is the same "
                                   "operation.\n\nRefused with exit 2 and nothing written: an input that is not "
                                   "a results file, scenes that differ beyond run.first_realisation and "
                                   "run.realisations, overlapping indices, a gap in the indices (one run "
                                   "computes a contiguous range), an output that exists."))
    m.add_argument("inputs", nargs="+", metavar="FILE.h5", help="results files written by `run` or `merge`")
    m.add_argument("-o", "--output", required=True, metavar="ALL.h5", help="merged results file (must not exist)")
    c = sub.add_parser("scene", help="print the resolved scene (TOML) and exit", formatter_class=fmt,
                       epilog=settings_help())
    _scene_args(c)
    return p


def _wrap(text: str) -> str:
    import textwrap
    return "\n\n".join(textwrap.fill(par, 100) for par in text.split("\n\n"))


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
    if argv[0] == "campaign":
        return _campaign(argv[1:])
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.command == "summary":
        return _summary(args)
    if args.command == "equilibrate":
        return _equilibrate(args)
    if args.command == "merge":
        return _merge(args)
    if args.command == "scene":
        try:
            sc = load(args.scene, args.overrides)
        except _scene.SceneError as exc:
            print(f"epm_mpi: error: {exc}", file=sys.stderr)
            return EXIT_INPUT
        sys.stdout.write(sc.to_toml())
        return EXIT_OK
    return _run(args)


def _equilibrate_parser(sub, fmt):
    import dataclasses
    from .branching import Rule
    e = sub.add_parser("equilibrate", formatter_class=fmt, epilog=settings_help(),
                       help="warm one fresh field up until stationary and save its state (for run.branch_from)",
                       description=_wrap("Warm one fresh field of the scene up until the block rule says "
                                         "stationary (epm_mpi.branching: no trend beyond --z-max in the last "
                                         "--tested fraction of the run, split into --sub-blocks pieces) and "
                                         "write its state, with the stationarity record, to STATE.h5. Realisations branch from it with "
                                         "--set run.branch_from=STATE.h5. One realisation: one process. Exit 1 "
                                         "(the state is still written) when max_strain is reached first."))
    _scene_args(e)
    e.add_argument("-o", "--output", required=True, metavar="STATE.h5", help="state file to write")
    e.add_argument("--overwrite", action="store_true", help="replace an existing state file")
    e.add_argument("--restart", action="store_true",
                   help="resume the equilibration saved in STATE.h5.checkpoint/ (by SIGTERM/SIGINT or the "
                        "periodic save), after checking it was made with this scene and rule")
    e.add_argument("--checkpoint-interval", type=_nonneg, default=300.0, metavar="SECONDS",
                   help="save the equilibration's progress at a block boundary this often (0: only on "
                        "SIGTERM/SIGINT, which stop it with exit 3)")
    e.add_argument("--tile-from", metavar="SMALL.h5", default="",
                   help="start from this stationary state of L/2 (same model and protocol), tiled 2^d times, "
                        "instead of a fresh field (docs/campaigns.md, 'Cheaper equilibrations'); the rule's "
                        "floor and cap count the strain from that start")
    e.add_argument("--quiet", "-q", action="store_true", help="warnings only")
    for f in dataclasses.fields(Rule):
        e.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default,
                       help=f"{f.metadata['doc']} (default {_fmt(f.default)})")


def _equilibrate(args) -> int:
    import dataclasses
    from . import branching, ensemble
    _setup_logging(0, 1, args.quiet)
    if ensemble.launched_by_mpi() and ensemble._launcher_size() > 1:
        print("epm_mpi: error: equilibrate runs one realisation: start it as one process, not under mpirun -n "
              f"{ensemble._launcher_size()}", file=sys.stderr)
        return EXIT_INPUT
    try:
        scene = load(args.scene, args.overrides)
        if scene.run.branch_from:
            raise _scene.SceneError("run.branch_from", scene.run.branch_from,
                                    "empty for an equilibration (it starts from a fresh field)")
        rule = branching.Rule(**{f.name: getattr(args, f.name) for f in dataclasses.fields(branching.Rule)})
        rule.validate(scene.lattice.L)
        start = branching.tiled_start(args.tile_from, scene, "--tile-from") if args.tile_from else None
    except _scene.SceneError as exc:
        print(f"epm_mpi: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    out = Path(args.output)
    if out.exists() and not args.overwrite:
        print(f"epm_mpi: error: {out} exists; pass --overwrite to replace it (it is left untouched)", file=sys.stderr)
        return EXIT_INPUT
    if not out.parent.is_dir():
        print(f"epm_mpi: error: {out.parent}: output directory does not exist", file=sys.stderr)
        return EXIT_INPUT
    ck = branching.EquilibrationCheckpoint(branching.checkpoint_path(out))
    if ck.exists() and not args.restart:
        print(f"epm_mpi: error: {ck.path} holds an unfinished equilibration: resume it with --restart, or move "
              f"it away to start afresh (it is left untouched)", file=sys.stderr)
        return EXIT_INPUT
    if args.restart and ck.exists():
        try:
            ck.load(scene, rule)  # refuse a foreign checkpoint before any work
        except ValueError as exc:
            print(f"epm_mpi: error: {exc}", file=sys.stderr)
            return EXIT_INPUT

    def report(r):
        last = r["last"]
        if last is not None:
            log.info("strain %.4g (%d blocks): trend in the last %.0f%% of the run (--tested %g) %s", r["strain"],
                     r["blocks"], 100 * rule.tested, rule.tested, ", ".join(f"{k} {v:.2f} sigma" for k, v in last["z"].items()))
    from . import jit
    jit.announce(log)
    sig = ensemble._Signals().install()
    try:
        real, record = branching.equilibrate(scene, rule, report=None if args.quiet else report, checkpoint=ck,
                                             resume=args.restart, stop=lambda: bool(sig.stop),
                                             save_every=args.checkpoint_interval, start=start)
        digest = branching.write_state(out, scene, real, record)
        ck.discard()
    except branching.Stopped as exc:
        print(f"epm_mpi: stopped: {exc} (resume with --restart)", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # noqa: BLE001 - one clear line
        log.debug("traceback", exc_info=True)
        print(f"epm_mpi: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAIL
    finally:
        sig.restore()
    verdict = "stationary" if record["stationary"] else "NOT stationary"
    log.info("wrote %s (digest %s): %s after strain %.4g, %d events, %.1f s", out, digest[:12], verdict,
             record["strain"], record["events"], record["wall"])
    if not record["stationary"]:
        print(f"epm_mpi: error: {out}: not stationary by max_strain = {record['strain_cap']:g} (the state is "
              f"written, but run.branch_from refuses it): raise --max-strain", file=sys.stderr)
        return EXIT_FAIL
    return EXIT_OK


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

    def fail(msg, code):  # a signal's stop is no error: it checkpointed and resumes
        if root:
            print(f"epm_mpi: {'stopped' if code == EXIT_INTERRUPTED else 'error'}: {msg}", file=sys.stderr)
        return code

    try:
        scene = load(args.scene, args.overrides)
    except _scene.SceneError as exc:
        return fail(exc, EXIT_INPUT)
    show = root and not args.quiet and (args.progress or sys.stderr.isatty())
    if root:
        idx = scene.realisation_indices
        log.info("scene %s: %dD %s, %s, L=%d, %d realisations (indices %d..%d) on %d rank%s -> %s",
                 args.scene or "(default)", scene.lattice.d, scene.model.kernel, scene.protocol.kind,
                 scene.lattice.L, len(idx), idx.start, idx.stop - 1, comm.size, "s" if comm.size > 1 else "",
                 args.output)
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
        return fail(f"{exc}{' (resume with --restart)' if exc.checkpoint else ''}", EXIT_INTERRUPTED)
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
        from .analysis.methods.stationarity import stationarity_warnings as check
        return [str(w) for w in check(res)]
    except Exception as exc:  # noqa: BLE001 - a summary must still be printed
        log.debug("stationarity check failed", exc_info=True)
        return [f"{res.get('path', '?')}: stationarity not checked ({type(exc).__name__}: {exc})"]


def _merge(args) -> int:
    from . import merge
    try:
        out, warnings = merge.merge_files(args.inputs, args.output)
    except merge.MergeError as exc:
        print(f"epm_mpi: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except OSError as exc:  # disk full, I/O error: the partial output was removed
        print(f"epm_mpi: error: writing {args.output} failed: {exc.strerror or exc}; nothing was written",
              file=sys.stderr)
        return EXIT_FAIL
    for w in warnings:
        print(f"epm_mpi: warning: {w}", file=sys.stderr)
    print(f"epm_mpi: merged {len(args.inputs)} files into {out}", file=sys.stderr)
    return EXIT_OK


def _summary(args) -> int:
    from . import store
    try:
        res = store.read_results(args.results)
    except store.ResultsError as exc:
        print(f"epm_mpi: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    summ = store.summarize(res)
    from . import branching
    branch = branching.summary(res["attrs"], res["scene"])
    if branch is not None:
        summ["branch"] = branch
    summ["warnings"] = store.measurement_warnings(res["scene"], summ["avalanches"], summ["flowing"],
                                                  summ["n_realisations"]) + stationarity_warnings(res)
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

    if s.get("first_realisation") is not None:
        lines.append(f"  {'realisations':<18} indices {s['first_realisation']}..{s['last_realisation']}")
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
    if "branch" in s:
        b = s["branch"]
        strain = "-" if b["equilibration_strain"] is None else f"{b['equilibration_strain']:.6g}"
        verdict = {True: "stationary", False: "NOT stationary"}.get(b["stationary"], "verdict unknown")
        row("branch_from", f"{b['branch_from']} (digest {str(b['digest'])[:12]}; equilibrated over strain "
                           f"{strain}, {verdict}; then {b['decorrelation_strain']:.6g} decorrelation strain)")
        row("equilibration", "; ".join(b["shortcuts"]) if b["shortcuts"] else
            "no shortcut (a fresh field, exact dynamics, float64)")
    for w in s.get("warnings", ()):
        lines.append(f"warning: {w}")
    return "\n".join(lines)


# ---------------------------------------------------------------- campaign
def _campaign_parser() -> tuple[argparse.ArgumentParser, dict]:
    fmt = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(
        prog="python -m epm_mpi campaign", formatter_class=fmt,
        description="Campaigns: a base scene and members (sizes L, Sigma or fractions, realisations, warm-up and "
                    "strain per size) in one TOML file (docs/campaigns.md).\n\n"
                    "  campaign plan FILE [--dir DIR]              every run, its estimated events and core-hours\n"
                    "  [mpirun -n N] python -m epm_mpi campaign run FILE [--dir DIR]   run (resumable)\n"
                    "  campaign jobs FILE --scheduler slurm|pbs    array job scripts under DIR/jobs\n"
                    "  campaign report FILE                         estimated beside actual core-hours per member\n"
                    "  campaign fit FILE [--json|--markdown] [fit options]   the exponent table with drifts\n"
                    "  campaign fit FILE --with OTHER.toml:DIR ...  one table over several campaigns' outputs\n\n"
                    "DIR defaults to ./NAME (NAME = campaign.name, else the file's stem).")
    sub = p.add_subparsers(dest="action", required=True)
    subs = {}
    for name, what in (("plan", "print every run with its estimated cost"), ("run", "run every member"),
                       ("jobs", "write batch job scripts"), ("report", "estimated vs actual core-hours"),
                       ("fit", "the exponent table over the campaign's outputs")):
        s = sub.add_parser(name, help=what, formatter_class=fmt)
        s.add_argument("file", metavar="CAMPAIGN.toml", help="the campaign file (docs/campaigns.md)")
        s.add_argument("--dir", default=None, help="campaign directory (default ./NAME)")
        subs[name] = s
    for name in ("plan", "report"):
        subs[name].add_argument("--calibrate", action="store_true",
                                help="re-measure the cost model even where the cache has it")
        subs[name].add_argument("--cost-cache", default=None, metavar="PATH",
                                help="cost model cache (default $EPM_MPI_COST_CACHE, else "
                                     "$XDG_CACHE_HOME/epm_mpi/cost_model.json)")
        subs[name].add_argument("--json", action="store_true", help="print JSON")
    subs["run"].add_argument("--checkpoint-interval", type=_nonneg, default=60.0, metavar="SECONDS",
                             help="seconds between checkpoints of unfinished realisations (default 60)")
    subs["run"].add_argument("--quiet", "-q", action="store_true", help="warnings only")
    subs["run"].add_argument("--max-L", type=int, default=None, metavar="L",
                             help="run only the runs with L <= this (the cheap part first; run again without it "
                                  "for the rest)")
    j = subs["jobs"]
    j.add_argument("--scheduler", choices=("slurm", "pbs"), required=True,
                   help="the batch system the scripts are for: slurm (sbatch, srun) or pbs (PBS Pro: qsub, #PBS -J "
                        "arrays; not Torque)")
    j.add_argument("--ntasks", type=int, default=32, metavar="N",
                   help="the most MPI ranks an array task asks for (default 32): each task asks for "
                        "min(N, its realisations), one rank per realisation, so --chunk 4 asks for 4; tasks of "
                        "different rank counts go to separate arrays, all submitted by jobs/submit_<scheduler>.sh")
    j.add_argument("--time", default="24:00:00", metavar="HH:MM:SS", help="time limit per task (default 24:00:00)")
    j.add_argument("--chunk", type=int, default=0, metavar="M",
                   help="split runs of more than M realisations into chunks of M, one array task each, merged "
                        "afterwards (needs run.first_realisation and `epm_mpi merge`; default 0: no chunks)")
    j.add_argument("--python", default="python",
                   help="python command in the scripts, run after the set-up (default python)")
    j.add_argument("--setup", action="append", default=None, metavar="LINE",
                   help="a shell line every job script runs first, before python (repeatable, in order: "
                        "`--setup 'module load openmpi' --setup '. ~/venv/bin/activate'`); default: activate the "
                        "Python that runs `campaign jobs` (its venv, else its directory first on PATH); "
                        "--setup '' for none")
    j.add_argument("--equilibration-time", default=None, metavar="HH:MM:SS",
                   help="time limit of each equilibration task of branched members (default: from the plan, 3x "
                        "the largest estimated equilibration and at least 10 minutes; calibrates the cost model "
                        "where its cache lacks it)")
    j.add_argument("--cost-cache", default=None, metavar="PATH", help="cost model cache (as for plan)")
    f = subs["fit"]
    from .analysis.main import EXIT_RULE, _table_options
    f.epilog = _wrap("Every fit option (--window, --n-resamples, ...: `python -m epm_mpi fit --help`) is passed "
                     "on.\n\n" + EXIT_RULE.format(no_output=", or no finished output",
                                                  strict_extra=", or an output is missing"))
    _table_options(f)  # --wide, --strict: as fit's
    # One fit can feed both outputs: with FILE each is written there (after the fit succeeded), without
    # it printed; the bootstrap of a production table takes minutes, so it should not run twice.
    f.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                   help="JSON, printed or written to FILE")
    f.add_argument("--markdown", nargs="?", const="-", default=None, metavar="FILE",
                   help="Markdown, printed or written to FILE")
    f.add_argument("--with", dest="with_", action="append", default=[], metavar="CAMPAIGN.toml[:DIR]",
                   help="fit the outputs of another campaign (directory DIR, default ./NAME) together with this "
                        "one's, as one table: for example the extremal sizes of one campaign, fixed stress at "
                        "Sigma_c of a second and the flow curve near Sigma_c of a third (repeatable)")
    f.add_argument("--figures", default=None, metavar="DIR",
                   help="also draw the figure of every paper measurement into DIR (DIR/<d>d with several "
                        "dimensions), from the fit that fills the table, each titled with its row")
    return p, subs


def _campaign(argv) -> int:
    from . import campaign as cp
    p, _ = _campaign_parser()
    try:
        args, rest = p.parse_known_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if rest and args.action != "fit":
        print(f"epm_mpi campaign: error: unrecognized arguments: {' '.join(rest)}", file=sys.stderr)
        return EXIT_INPUT
    try:
        camp = cp.load(args.file)
    except cp.CampaignError as exc:
        print(f"epm_mpi campaign: error: {args.file}: {exc}", file=sys.stderr)
        return EXIT_INPUT
    directory = Path(args.dir) if args.dir else camp.default_dir()
    if args.action == "run":
        return _campaign_run(cp, camp, directory, args)
    try:  # Sigma relative to a Sigma_c fitted from the campaign's extremal member, once its outputs are done
        camp = cp.resolve_sigma_c(camp, directory, log=lambda m: print(m, file=sys.stderr))
    except cp.CampaignError as exc:
        print(f"epm_mpi campaign: error: {args.file}: {exc}", file=sys.stderr)
        return EXIT_INPUT
    if camp.waiting and args.action == "jobs":
        print(f"epm_mpi campaign: warning: {len(camp.waiting)} runs wait for Sigma_c (extremal member "
              f"{', '.join(sorted({r.sigma_from for r in camp.waiting}))} not done): no scene or task written for "
              "them; run `campaign jobs` again once its outputs are done", file=sys.stderr)
    if args.action == "jobs":
        if args.ntasks < 1 or args.chunk < 0:
            print("epm_mpi campaign: error: --ntasks must be >= 1 and --chunk >= 0", file=sys.stderr)
            return EXIT_INPUT
        eq_time = args.equilibration_time
        if eq_time is None and any(r.branched for r in camp.runs):
            from . import cost
            est = cp.estimates(camp, cost.Cache(args.cost_cache), log=lambda m: print(m, file=sys.stderr))
            eq_time = cp.walltime_of(max(est[r.state_file]["core_hours"] for r in camp.runs if r.branched))
        try:  # a tiled start whose source nothing makes (jobs.equilibration_tasks): refused before any file
            removed = []
            written = cp.write_jobs(camp, directory, args.scheduler, args.ntasks, args.time, args.chunk, args.python,
                                    equilibration_walltime=eq_time, setup=args.setup, removed=removed)
        except cp.CampaignError as exc:
            print(f"epm_mpi campaign: error: {args.file}: {exc}", file=sys.stderr)
            return EXIT_INPUT
        for path in written:
            print(path)
        for path in removed:
            print(f"epm_mpi campaign: removed {path}: written by an earlier `campaign jobs`, not part of this set",
                  file=sys.stderr)
        return EXIT_OK
    if args.action == "fit":
        sources = [(camp, directory)]
        for spec in args.with_:
            path, _, d = spec.partition(":")
            try:
                other = cp.load(path)
                odir = Path(d) if d else other.default_dir()
                other = cp.resolve_sigma_c(other, odir, log=lambda m: print(m, file=sys.stderr))
            except cp.CampaignError as exc:
                print(f"epm_mpi campaign: error: --with {spec}: {exc}", file=sys.stderr)
                return EXIT_INPUT
            except OSError as exc:
                print(f"epm_mpi campaign: error: --with {spec}: a campaign file ({exc})", file=sys.stderr)
                return EXIT_INPUT
            if any(o.name == other.name for o, _ in sources):
                print(f"epm_mpi campaign: error: --with {spec}: campaign {other.name} is already in the fit",
                      file=sys.stderr)
                return EXIT_INPUT
            sources.append((other, odir))
        return _campaign_fit(cp, sources, args, rest)
    from . import cost
    cache = cost.Cache(args.cost_cache)
    est = cp.estimates(camp, cache, force=args.calibrate, log=lambda m: print(m, file=sys.stderr))
    if args.action == "plan":
        rows = cp.plan_rows(camp, directory, est)
        if args.json:
            print(json.dumps({"campaign": camp.name, "dir": str(directory), "cost_cache": str(cache.path),
                              "machine": cost.machine(), "runs": rows,
                              "total_core_hours": sum(r["core_hours"] for r in rows if r["core_hours"] is not None),
                              "waiting": len(camp.waiting)}, indent=1))
        else:
            sys.stdout.write(cp.format_plan(camp, directory, rows, cache.path))
        return EXIT_OK
    rows = cp.report_rows(camp, directory, est)
    print(json.dumps(rows, indent=1) if args.json else cp.format_report(rows), end="" if not args.json else "\n")
    return EXIT_OK


def _campaign_run(cp, camp, directory, args) -> int:
    from . import ensemble
    from .restart import CheckpointError
    try:
        comm = ensemble.get_comm()
    except RuntimeError as exc:
        print(f"epm_mpi: error: {exc}", file=sys.stderr)
        return EXIT_FAIL
    _setup_logging(comm.rank, comm.size, args.quiet)
    root = comm.rank == 0

    def fail(msg, code):
        if root:
            print(f"epm_mpi campaign: {'stopped' if code == EXIT_INTERRUPTED else 'error'}: {msg}",
                  file=sys.stderr)
        return code
    try:
        camp = cp.run_campaign(camp, directory, comm, checkpoint_interval=args.checkpoint_interval, log=log.info,
                               max_L=args.max_L)
    except cp.CampaignError as exc:
        return fail(f"{args.file}: {exc}", EXIT_INPUT)
    except (cp.MismatchError, FileExistsError, CheckpointError, ensemble.SetupError) as exc:
        return fail(exc, EXIT_INPUT)
    except ensemble.Interrupted as exc:
        return fail(f"{exc}; run the campaign again to resume", EXIT_INTERRUPTED)
    except Exception as exc:  # noqa: BLE001 - one clear line, traceback at debug level
        log.debug("traceback", exc_info=True)
        return fail(f"{type(exc).__name__}: {exc}", EXIT_FAIL)
    if root:
        held = args.max_L is not None and any(r.scene.lattice.L > args.max_L for r in camp.runs)
        log.info("campaign %s: every run%s done in %s%s", camp.name,
                 f" with L <= {args.max_L}" if held else "", directory,
                 f"; {len(camp.waiting)} runs still wait for Sigma_c" if camp.waiting else "")
    return EXIT_OK


def _campaign_fit(cp, sources, args, rest) -> int:
    """The fit pipeline (epm_mpi.analysis) over the outputs of one campaign, or of several (``--with``), one
    table per dimension."""
    from . import store
    from .analysis import main as amain
    from .analysis.common import AnalysisError
    from .analysis.pipeline import analyse
    from .analysis.output.table import to_dict
    outputs = {k: v for k, v in (("json", args.json), ("markdown", args.markdown)) if v is not None}
    if list(outputs.values()).count("-") > 1:
        print("epm_mpi campaign: error: --json and --markdown both print to standard output: give at least "
              "one of them a FILE (--json table.json --markdown table.md)", file=sys.stderr)
        return EXIT_INPUT
    for flag, path in outputs.items():
        if path != "-" and (Path(path).is_dir() or not Path(path).absolute().parent.is_dir()):
            print(f"epm_mpi campaign: error: --{flag} {path}: not a file in an existing directory",
                  file=sys.stderr)
            return EXIT_INPUT
    done = [(i, r, p) for i, (camp, directory) in enumerate(sources) for r, p in cp.finished_outputs(camp, directory)]
    missing = [m for camp, directory in sources for m in cp.missing_outputs(camp, directory)]
    for camp, directory in sources:
        if not cp.finished_outputs(camp, directory):
            print(f"epm_mpi campaign: error: no finished outputs of {camp.name} in {directory} (run `campaign run` "
                  "first): no table made", file=sys.stderr)
            return EXIT_FAIL
    fp = amain._Parser(prog="epm_mpi campaign fit")
    amain._common(fp)
    try:
        fargs = fp.parse_args([str(p) for _, _, p in done] + list(rest))
        results = {(i, r.output): res for (i, r, _), res in zip(done, amain._read(fargs.files))}
    except (AnalysisError, store.ResultsError) as exc:
        print(f"epm_mpi campaign: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except SystemExit as exc:
        return int(exc.code or 0)
    parts = []
    for d in sorted({res["scene"].lattice.d for res in results.values()}):
        sub = {k: v for k, v in results.items() if v["scene"].lattice.d == d}
        # each campaign's own outputs of this dimension, by output name
        own = [(camp, directory, {o: v for (i, o), v in sub.items() if i == j})
               for j, (camp, directory) in enumerate(sources)]
        own = [s for s in own if s[2]]
        try:
            opt, resampler = amain._setup(fargs)
            rep = analyse(list(sub.values()), opt, resampler)
            dropped_list = [res for camp, _, res in own for res in cp.drop_smallest(camp, res)]
            dropped = None
            if dropped_list:
                opt2, rs2 = amain._setup(fargs)
                dropped = analyse(dropped_list, opt2, rs2)
        except AnalysisError as exc:
            print(f"epm_mpi campaign: error: {d}D: {exc}", file=sys.stderr)
            return EXIT_FAIL
        rows = cp.table(rep, dropped)
        cp.attach_core_hours_of(rows, own, rep.data.get("flow_sigma_c"))
        stat = []
        for camp, directory, res in own:
            for s in cp.stationarity(camp, directory, res, fargs.z_max):
                if len(sources) > 1:
                    s["member"] = f"{camp.name}/{s['member']}"
                stat.append(s)
        fit = to_dict(rep)
        if args.figures is not None:
            from .analysis.output.figures import paper_figures
            dims = {res["scene"].lattice.d for res in results.values()}
            paper_figures(list(sub.values()), rep, str(Path(args.figures) / f"{d}d") if len(dims) > 1
                          else args.figures)
        parts.append({"d": d, "table": rows, "paper": cp.paper_rows(rows, fit), "fit": fit, "stationarity": stat})
    name = "+".join(camp.name for camp, _ in sources)
    texts = {"json": lambda: json.dumps({"campaign": name, "dir": str(sources[0][1]),
                                         "campaigns": [{"name": c.name, "dir": str(p)} for c, p in sources],
                                         "missing": missing, "tables": parts},
                                        indent=1, allow_nan=False) + "\n",
             "markdown": lambda: cp.format_fit_markdown(name, parts, missing)}
    if not outputs:
        sys.stdout.write(cp.format_fit_text(name, parts, missing, amain.text_width(args.wide)))
    for flag, path in outputs.items():
        if path == "-":
            sys.stdout.write(texts[flag]())
        else:  # an old table survives a failed write
            from .restart import atomic_text
            atomic_text(Path(path), texts[flag]())
    made = any(p["table"] for p in parts)
    failed = sum(len(p["fit"]["errors"]) for p in parts)
    code = amain.exit_status(made, bool(missing or failed), args.strict)
    if missing or failed or not made:  # counts only: the messages are in the output
        print(f"epm_mpi campaign fit: {len(missing)} outputs missing, {failed} estimates refused or failed (each "
              f"listed with its reason in the output); exit {code} ({'table made' if made else 'no table'}"
              f"{', --strict' if args.strict and made else ''})", file=sys.stderr)
    return code
