"""Argument handling of ``python -m epm_mpi fit`` and ``python -m epm_mpi plot``."""
from __future__ import annotations

import argparse
import sys

from .common import MIN_REALISATIONS, AnalysisError, parse_window


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # raise instead of exiting, so *_main return an exit code
        raise AnalysisError(f"{self.prog}: {message}")


def _common(p: argparse.ArgumentParser) -> None:
    from .pipeline import WINDOW_NAMES
    from .report import MAX_COLLAPSE_CHI2
    p.add_argument("files", nargs="+", metavar="FILE.h5", help="result files (several L and protocols)")
    p.add_argument("--window", action="append", default=[], metavar="NAME=LO:HI",
                   help="fit window, repeatable; either bound may be empty. NAME is one of: " +
                   "; ".join(f"{k}: {v}" for k, v in WINDOW_NAMES.items()))
    p.add_argument("--n-resamples", type=int, default=500, help="bootstrap replicates (default 500)")
    p.add_argument("--confidence", type=float, default=0.95, help="confidence level of the intervals (default 0.95)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap resampling (default 0)")
    p.add_argument("--min-realisations", type=int, default=MIN_REALISATIONS,
                   help=f"fewest realisations per file to bootstrap over (default {MIN_REALISATIONS})")
    p.add_argument("--small-sample-correction", action="store_true",
                   help="widen intervals by sqrt(n/(n-1)) t_(n-1)/z for n realisations per file "
                        "(percentile intervals from few realisations undercover; see docs/analysis.md)")
    p.add_argument("--sigma-c", type=float, default=None,
                   help="Sigma_c for the Herschel-Bulkley fit (default: the extremal extrapolation if "
                        "extremal files are given, else fitted with beta)")
    p.add_argument("--px-form", choices=("power", "offset", "both"), default="both",
                   help="P(x) model: x^theta, P0 + c x^theta, or both (default)")
    p.add_argument("--theta-from", choices=("auto", "px", "increment"), default="auto",
                   help="theta used in the tau scaling relation (auto: P(x) at the largest L, else <DeltaSigma>(L))")
    p.add_argument("--max-collapse-chi2", type=float, default=MAX_COLLAPSE_CHI2, metavar="Q",
                   help="also refuse a collapse (d_f, z, beta) whose chi2 per overlapping point exceeds Q (default: "
                        "none, the systematic-interval rule decides, docs/analysis.md); its bootstrap interval is "
                        "widened by sqrt(chi2/pt)")
    p.add_argument("--z-max", type=float, default=3.0,
                   help="stationarity: warn when a trend across strain blocks exceeds this many errors (default 3)")


def _setup(args):
    from .methods.bootstrap import Resampler
    from .pipeline import WINDOW_NAMES, Options
    windows = {}
    for w in args.window:
        name, win = parse_window(w)
        if name not in WINDOW_NAMES:
            raise AnalysisError(f"--window {w!r}: unknown window {name!r}; windows are {', '.join(WINDOW_NAMES)}")
        windows[name] = win
    # the paper's line (form loglog) is always fitted: it is theta's paper row
    forms = ("loglog", "offset", "power") if args.px_form == "both" else ("loglog", args.px_form)
    if not args.max_collapse_chi2 > 0:
        raise AnalysisError(f"--max-collapse-chi2 {args.max_collapse_chi2}: must be a positive number")
    opt = Options(windows=windows, px_forms=forms, sigma_c=args.sigma_c, theta_from=args.theta_from,
                  z_max=args.z_max, max_collapse_chi2=args.max_collapse_chi2)
    resampler = Resampler(args.n_resamples, args.confidence, args.seed, args.min_realisations,
                   small_sample=args.small_sample_correction)
    return opt, resampler


def _read(paths):
    from .. import store  # lazily: the analysis does not need the store to be importable
    out = []
    for p in paths:
        try:
            out.append(store.read_results(p))
        except store.ResultsError as exc:
            raise AnalysisError(str(exc)) from None  # the message names the file
    return out


def _write(text: str, dest: str) -> None:
    if dest == "-":
        sys.stdout.write(text)
    else:
        with open(dest, "w") as fh:
            fh.write(text)


def _prepare(p, argv, check=None):
    """Parse, set up and read the files; an exit code (2 bad input, 0 --help) instead if that fails."""
    try:
        args = p.parse_args(argv)
        if check is not None:
            check(args)
        opt, resampler = _setup(args)
        return args, opt, resampler, _read(args.files)
    except AnalysisError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0)


EXIT_RULE = ("exit status: 0 when a table was made, even if some of its rows failed or were refused (each is listed "
             "in the output with its reason); 1 when no table could be made (not one estimate{no_output}); 2 for "
             "bad input (options, unreadable files); with --strict, also 1 when any row failed or was refused"
             "{strict_extra}.")


def exit_status(made: bool, problems: bool, strict: bool) -> int:
    """The one rule of ``fit`` and ``campaign fit`` (:data:`EXIT_RULE`)."""
    return 0 if made and not (strict and problems) else 1


def _table_options(p) -> None:
    """The options ``fit`` and ``campaign fit`` share beyond the analysis ones (:func:`_common`)."""
    p.add_argument("--wide", action="store_true",
                   help="print each table as one line a row however wide (default: rows that do not fit the "
                        "terminal width are printed as blocks, one cell a field)")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 when any row failed or was refused (and, for campaign fit, when an output is "
                        "missing), not only when no table could be made")


def text_width(wide: bool) -> int | None:
    """The width a text table is wrapped to: the terminal's ($COLUMNS, else 100 off a terminal); None with
    ``--wide``."""
    import shutil
    return None if wide else shutil.get_terminal_size((100, 24)).columns


def fit_main(argv: list[str]) -> int:
    """``fit FILE.h5 [...] [--json] [--markdown] [--json-file P] [--markdown-file P] [--window NAME=LO:HI ...]``.

    Prints the text table (stdout); ``--json`` / ``--markdown`` print those formats instead; ``--json-file``
    / ``--markdown-file`` also write them to a file. Every format carries the warnings and errors, printed
    there once (not again on stderr); the exit status follows :data:`EXIT_RULE`."""
    p = _Parser(prog="epm_mpi fit", description="Critical exponents with bootstrap intervals from result files.",
                epilog=EXIT_RULE.format(no_output="", strict_extra=""))
    _common(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of the text table")
    p.add_argument("--markdown", action="store_true", help="print a Markdown table instead of the text table")
    p.add_argument("--json-file", metavar="PATH", help="also write the JSON to PATH")
    p.add_argument("--markdown-file", metavar="PATH", help="also write the Markdown table to PATH")
    _table_options(p)
    def refuse_inputs_as_outputs(args):
        for dest in (args.json_file, args.markdown_file):
            if dest is not None and dest in args.files:
                raise AnalysisError(f"refusing to overwrite the input file {dest} with a table")

    prepared = _prepare(p, argv, refuse_inputs_as_outputs)
    if isinstance(prepared, int):
        return prepared
    args, opt, resampler, results = prepared
    from .pipeline import analyse
    from .output.table import format_text, to_json, to_markdown
    try:
        report = analyse(results, opt, resampler)
    except AnalysisError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        sys.stdout.write(to_json(report) + "\n")
    if args.markdown:
        sys.stdout.write(to_markdown(report))
    if not (args.json or args.markdown):
        sys.stdout.write(format_text(report, text_width(args.wide)))
    try:
        if args.json_file:
            _write(to_json(report) + "\n", args.json_file)
        if args.markdown_file:
            _write(to_markdown(report), args.markdown_file)
    except OSError as exc:
        print(f"error: cannot write {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    problems = bool(report.errors) or any(e.refused for e in report.rows)
    code = exit_status(bool(report.rows), problems, args.strict)
    if problems or not report.rows:
        print(f"epm_mpi fit: {problem_count(report)}; exit {code} ({'no table' if not report.rows else 'table made'}"
              f"{', --strict' if args.strict and report.rows else ''})", file=sys.stderr)
    return code


def problem_count(report) -> str:
    """One line of counts for stderr, the messages themselves being in the table."""
    refused = sum(e.refused for e in report.rows)
    return (f"{len(report.rows)} estimates ({refused} refused), {len(report.errors)} failed, "
            f"{len(report.warnings)} warnings: each listed with its reason in the output")


def plot_main(argv: list[str]) -> int:
    """``plot FILE.h5 [...] -o DIR``: PNG figures (names printed, one a line)."""
    p = _Parser(prog="epm_mpi plot", description="Figures (PNG) from result files.")
    _common(p)
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="directory for the PNG files")
    prepared = _prepare(p, argv)
    if isinstance(prepared, int):
        return prepared
    args, opt, resampler, results = prepared
    from .pipeline import analyse
    from .output.figures import plot_all
    try:
        report = analyse(results, opt, resampler)
        # every file and estimator, then the figure of every paper measurement (titled with its row)
        paths = plot_all(results, report, args.output)
    except AnalysisError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"error: cannot write figures to {args.output}: {exc}", file=sys.stderr)
        return 2
    for w in report.warnings:
        print(f"warning: {w}", file=sys.stderr)
    for path in paths:
        print(path)
    if not paths:
        print("error: nothing to plot in these files", file=sys.stderr)
        return 1
    return 0
