"""The exponent table as text, JSON and Markdown.

Every number is printed with its bootstrap interval (confidence level and
number of replicates in the header) and the window it was fitted in."""
from __future__ import annotations

import json

from ..exponents import PAPER_METHODS
from ..methods.bootstrap import Estimate

_HEAD = ("quantity", "value", "CI", "fit quality", "window", "window moved", "method", "data", "n_real")
_BY_HEAD = ("exponent", "estimator", "value", "CI", "status", "fit quality", "window", "window moved", "data")
#: The rows that estimate each exponent (Estimate.name), for the by-exponent table.
EXPONENT_ROWS = {"theta": ("theta",), "tau": ("tau", "tau (collapse)"), "d_f": ("d_f",), "z": ("z",),
                 "nu": ("nu",), "Sigma_c": ("Sigma_c",), "beta": ("beta",)}


def _fmt(v) -> str:
    if v is None:
        return "-"
    v = float(v)
    if v != v:
        return "nan"
    return f"{v:.4g}"


def _window(e: Estimate) -> str:
    parts = []
    for k, w in e.window.items():
        if isinstance(w, (list, tuple)) and len(w) == 2:
            parts.append(f"{k} in [{_fmt(w[0]) if w[0] is not None else '-inf'}, "
                         f"{_fmt(w[1]) if w[1] is not None else 'inf'}]")
        else:
            parts.append(f"{k}={w}")
    return "; ".join(parts) or "-"


def _quality(e: Estimate) -> str:
    """The goodness of fit and what it did to the interval (``Estimate.apply_scale_factor``)."""
    g = e.gof
    if not g:
        return "-"
    if g.get("value") is None:
        return f"{g['statistic']} untested (no dof)"
    s = f"{g['statistic']}={_fmt(g['value'])}"
    return s + (f", CI widened x{g['scale']:.3g}" if g.get("scale", 1.0) > 1 else "")


def _moved(e: Estimate) -> str:
    m = e.extra.get("window_moved")
    if not m:
        return "-"
    return "; ".join(f"{k}: {_fmt(v) if isinstance(v, (int, float)) else 'no fit'}" for k, v in m.items())


def _row(e: Estimate) -> tuple:
    failed = f" ({e.n_failed} failed)" if e.n_failed else ""
    name = e.name + (f" [{e.extra['from']}]" if e.extra.get("from") else "")
    return (name, _fmt(e.value), f"[{_fmt(e.lo)}, {_fmt(e.hi)}]{failed}", _quality(e), _window(e), _moved(e),
            e.method, e.source, e.n_real or "-")


def _status(e: Estimate) -> str:
    """refused, accepted, or accepted with what its rule found (the cut-off changing shape with L)."""
    if e.refused:
        return "refused"
    return f"accepted: {e.extra['status']}" if e.extra.get("status") else "accepted"


def by_exponent(report) -> list[dict]:
    """Per exponent: the paper's method first (``report.paper``; "not measured" when missing), then every
    other estimator of it, refused ones included and marked, then the scaling-relation prediction."""
    out = []
    paper = getattr(report, "paper", {}) or {}
    for exp, names in EXPONENT_ROWS.items():
        p = paper.get(exp)
        # the cut-off's rows say which level of it they read, and why that one (cutoff.apply_levels)
        read = f"; {p.extra['level_read']}" if p is not None and p.extra.get("level_read") else ""
        out.append({"exponent": exp, "role": "paper", "method": PAPER_METHODS.get(exp, "") + read,
                    "estimate": p, "status": _status(p) if p is not None else "not measured"})
        for e in report.rows:
            if e.name in names and e is not p:
                out.append({"exponent": exp, "role": "other", "method": e.method, "estimate": e,
                            "status": _status(e)})
        for rel, pred, _ in report.predictions:
            if pred.name == f"{exp} (predicted)":
                out.append({"exponent": exp, "role": "scaling relation", "method": rel, "estimate": pred,
                            "status": "predicted"})
    return out


def _by_row(r: dict) -> tuple:
    e = r["estimate"]
    if r["role"] == "paper":
        label = "paper: " + r["method"]
    else:
        label = r["role"] + (": " + e.name + (f" [{e.extra['from']}]" if e.extra.get("from") else "")
                             if r["role"] == "other" else ": " + r["method"])
    if e is None:
        return (r["exponent"], label, "-", "-", r["status"], "-", "-", "-", "-")
    failed = f" ({e.n_failed} failed)" if e.n_failed else ""
    return (r["exponent"], label, _fmt(e.value), f"[{_fmt(e.lo)}, {_fmt(e.hi)}]{failed}", r["status"],
            _quality(e), _window(e), _moved(e), e.source)


def _pred_rows(report) -> list[tuple]:
    out = []
    for rel, p, m in report.predictions:
        out.append((rel, f"{_fmt(p.value)} [{_fmt(p.lo)}, {_fmt(p.hi)}]",
                    f"{_fmt(m.value)} [{_fmt(m.lo)}, {_fmt(m.hi)}]" if m is not None else "not measured",
                    p.source, m.source if m is not None else "-"))
    return out


def _conf(report) -> str:
    es = report.rows + [p for _, p, _ in report.predictions]
    if not es:
        return ""
    e = es[0]
    return f"{100 * e.confidence:g}% bootstrap intervals over realisations, {e.n_resamples} resamples"


def grid(head, rows, width: int | None = None, indent: int = 0) -> list[str]:
    """Columns padded to their widest cell; when that is wider than ``width`` (None: never), one block a
    row instead: its first cell, then ``column: cell`` pairs wrapped to ``width`` beneath it, so that a
    terminal shows every cell without wrapping a line into the next."""
    import textwrap
    w = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    line = lambda r: "  ".join(str(x).ljust(n) for x, n in zip(r, w)).rstrip()  # noqa: E731
    if width is None or indent + sum(w) + 2 * (len(w) - 1) <= width:
        return [line(head), "  ".join("-" * n for n in w)] + [line(r) for r in rows]
    out = []
    for r in rows:
        out.append(str(r[0]))
        pairs = [f"{h}: {x}" for h, x in zip(head[1:], r[1:]) if str(x) not in ("", "-")]
        out += textwrap.wrap(";  ".join(pairs), max(20, width - indent - 4), initial_indent="    ",
                             subsequent_indent="    ", break_on_hyphens=False)
    return out


def format_text(report, width: int | None = None) -> str:
    """The tables, wrapped to ``width`` columns (None: as wide as their cells, ``fit --wide``)."""
    out = []
    out.append("files:")
    for f in report.files:
        extra = f" Sigma={f['sigma']:g}" if f.get("sigma") is not None else ""
        if f.get("first_realisation"):
            extra += f", indices {f['first_realisation']}..{f['first_realisation'] + f['n_real'] - 1}"
        out.append(f"  {f['path']}: {f['kind']} d={f['d']} L={f['L']}{extra}, {f['n_real']} realisations")
    out.append("")
    if report.rows:
        out.append("estimates (" + _conf(report) + "):")
        out.extend("  " + s for s in grid(_HEAD, [_row(e) for e in report.rows], width, 2))
    else:
        out.append("no estimates")
    if report.predictions:
        out.append("")
        out.append("scaling relations (prediction from the independent exponents vs measured):")
        out.extend("  " + s for s in grid(("relation", "predicted [CI]", "measured [CI]", "from", "measured in"),
                                          _pred_rows(report), width, 2))
    if report.rows:
        out.append("")
        out.append("by exponent (the paper's method first, the other estimators beside it):")
        out.extend("  " + s for s in grid(_BY_HEAD, [_by_row(r) for r in by_exponent(report)], width, 2))
    for title, items in (("warnings", report.warnings), ("errors", report.errors), ("skipped", report.skipped)):
        if items:
            out.append("")
            out.append(f"{title}:")
            out.extend(bullets(items, width))
    return "\n".join(out) + "\n"


def bullets(items, width: int | None = None, indent: int = 2) -> list[str]:
    """``- item`` lines, each wrapped to ``width`` (None: not wrapped) with its continuation indented."""
    import textwrap
    pad = " " * indent
    if width is None:
        return [f"{pad}- {s}" for s in items]
    return [ln for s in items for ln in textwrap.wrap(str(s), max(20, width), initial_indent=f"{pad}- ",
                                                      subsequent_indent=f"{pad}  ", break_on_hyphens=False)]


def to_dict(report) -> dict:
    return {
        "files": report.files,
        "estimates": [e.to_dict() for e in report.rows],
        "scaling_relations": [{"relation": rel, "predicted": p.to_dict(),
                               "measured": m.to_dict() if m is not None else None}
                              for rel, p, m in report.predictions],
        "by_exponent": [{"exponent": r["exponent"], "role": r["role"], "method": r["method"], "status": r["status"],
                         "estimate": r["estimate"].to_dict() if r["estimate"] is not None else None}
                        for r in by_exponent(report)],
        "warnings": report.warnings, "errors": report.errors, "skipped": report.skipped,
    }


def to_json(report) -> str:
    return json.dumps(to_dict(report), indent=2, allow_nan=False)


def _md(rows, head) -> list[str]:
    esc = lambda s: str(s).replace("|", "\\|")  # noqa: E731
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + [
        "| " + " | ".join(esc(x) for x in r) + " |" for r in rows]


def to_markdown(report) -> str:
    out = []
    if report.rows:
        out.append(f"**Estimates** ({_conf(report)})")
        out.append("")
        out.extend(_md([_row(e) for e in report.rows], _HEAD))
    if report.predictions:
        out.append("")
        out.append("**Scaling relations**")
        out.append("")
        out.extend(_md(_pred_rows(report), ("relation", "predicted [CI]", "measured [CI]", "from", "measured in")))
    if report.rows:
        out.append("")
        out.append("**By exponent** (the paper's method first, the other estimators beside it)")
        out.append("")
        out.extend(_md([_by_row(r) for r in by_exponent(report)], _BY_HEAD))
    for title, items in (("Warnings", report.warnings), ("Errors", report.errors), ("Skipped", report.skipped)):
        if items:
            out.append("")
            out.append(f"**{title}**")
            out.append("")
            out.extend(f"- {s}" for s in items)
    return "\n".join(out) + "\n"
