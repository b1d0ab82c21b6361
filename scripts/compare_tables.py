"""Two exponent tables of one campaign design, row by row: does each number agree within its combined
half-width? (issue 21, "Walk it": the 2D table rerun with branching against the committed one.)

    python scripts/compare_tables.py OLD.json NEW.json [--markdown]

Both files are `campaign fit --json` output, fitted by the same code. Rows are paired by their name, data and form
(``name``, ``sizes``, ``extra.form``, ``extra.from``): the same estimate on the same member, size and Sigma. For each pair: the two values,
the difference, the combined half-width sqrt(hw_old^2 + hw_new^2) (hw: half the 95% interval), and whether
|difference| <= combined half-width. A row in one table only is listed as such.
"""
from __future__ import annotations

import argparse
import json
import math
import sys


def rows(path: str) -> dict:
    d = json.load(open(path))
    out = {}
    for t in d["tables"]:
        for r in t["table"]:
            ex = r.get("extra", {})
            out[(t["d"], r["name"], r["sizes"], ex.get("form"), ex.get("from"))] = r
    return out


def half_width(r: dict) -> float:
    ci = r.get("ci") or [math.nan, math.nan]
    return (ci[1] - ci[0]) / 2 if None not in ci else math.nan


def compare(old: dict, new: dict) -> list[dict]:
    out = []
    for key in list(old) + [k for k in new if k not in old]:
        o, n = old.get(key), new.get(key)
        row = {"d": key[0], "name": key[1] + "".join(f" [{k}]" for k in key[3:] if k), "data": key[2]}
        if o is None or n is None:
            row["only_in"] = "new" if o is None else "old"
            out.append(row)
            continue
        hw = math.hypot(half_width(o), half_width(n))
        diff = n["value"] - o["value"]
        row.update(old=o["value"], new=n["value"], diff=diff, combined_half_width=hw,
                   agree=bool(abs(diff) <= hw), ratio=abs(diff) / hw if hw > 0 else math.inf,
                   old_core_hours=o.get("core_hours"), new_core_hours=n.get("core_hours"))
        out.append(row)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    res = compare(rows(a.old), rows(a.new))
    if a.json:
        json.dump(res, open(a.json, "w"), indent=1)
    f = lambda x: "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.4g}"  # noqa: E731
    if a.markdown:
        print("| quantity | data | committed | branched | difference | combined half-width | agree |")
        print("|---|---|---|---|---|---|---|")
    for r in res:
        if "only_in" in r:
            line = (f"| {r['name']} | {r['data']} | {'-' if r['only_in'] == 'new' else 'only here'} | "
                    f"{'-' if r['only_in'] == 'old' else 'only here'} | | | |") if a.markdown else \
                f"{r['name']:40s} {r['data'][:50]:50s} only in the {r['only_in']} table"
        elif a.markdown:
            line = (f"| {r['name']} | {r['data']} | {f(r['old'])} | {f(r['new'])} | {r['diff']:+.3g} | "
                    f"{f(r['combined_half_width'])} | {'yes' if r['agree'] else 'NO (%.1fx)' % r['ratio']} |")
        else:
            line = (f"{r['name']:40s} {r['data'][:50]:50s} {f(r['old']):>8s} {f(r['new']):>8s} {r['diff']:+9.3g} "
                    f"{f(r['combined_half_width']):>8s} {'agree' if r['agree'] else 'DIFFER %.1fx' % r['ratio']}")
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
