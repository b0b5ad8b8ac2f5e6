"""Render a leaderboard report: Markdown, CSV, JSON, LaTeX, HTML and a PNG chart.

Every renderer is a pure function of the report (no clock, no randomness),
so two runs write identical files.
"""

from __future__ import annotations

import csv
import html
import io
import json
import os
from typing import Any, Dict, List, Optional, Sequence

from ..constants import METRIC_NAMES

__all__ = ["write_outputs", "render_markdown", "render_csv", "render_latex", "render_html", "marks",
           "latex_table"]

METRICS = METRIC_NAMES
LATEX_NAMES = {"DET_l": "DET$_l$", "DET_t": "DET$_t$", "TOP_ll": "TOP$_{ll}$", "TOP_lt": "TOP$_{lt}$", "OLS": "OLS"}


def _f4(x: Optional[float]) -> str:
    return "-" if x is None else f"{x:.4f}"


def _pct(x: Optional[float]) -> str:
    return "-" if x is None else f"{100 * x:+.1f}%"


def _ci(ci: Optional[Sequence[float]]) -> str:
    return "" if not ci else f"[{ci[0]:.4f}, {ci[1]:.4f}]"


def _params(p: Any) -> str:
    if p is None or p == "":
        return "-"
    if isinstance(p, str):
        return p
    if p >= 1e6:
        return f"{p / 1e6:.2f}M"
    if p >= 1e3:
        return f"{p / 1e3:.0f}K"
    return str(p)


def marks(values: Sequence[float]) -> List[str]:
    """``"best"``, ``"second"`` or ``""`` for each value, on its 4-decimal rounding (ties alike)."""
    rounded = [round(v, 4) for v in values]
    distinct = sorted(set(rounded), reverse=True)
    best = distinct[0] if distinct else None
    second = distinct[1] if len(distinct) > 1 else None
    return ["best" if r == best else "second" if r == second else "" for r in rounded]


def _label(report: Dict[str, Any]) -> str:
    return ("SYNTHETIC DEMO: the entries are olv2bench.synthetic prediction sets named after the variants; "
            "they are not results of any model.") if report["synthetic"] else ""


def _scored_rows(report, protocol):
    return [e for e in report["entries"] if protocol in e["results"]]


# ------------------------------------------------------------------ Markdown


def render_markdown(report: Dict[str, Any]) -> str:
    out = io.StringIO()
    w = out.write
    w(f"# {report['title']}\n\n")
    if report["synthetic"]:
        w(f"> **{_label(report)}**\n\n")
    if report["note"]:
        w(report["note"] + "\n\n")
    g = report["ground_truth"]
    b = report["bootstrap"]
    w(f"Ground truth: `{g['path']}`, {g['frames']} frames in {g['segments']} segment(s). "
      f"Baseline: **{report['baseline']}**. Intervals: 95% paired bootstrap over frames "
      f"({b['resamples']} resamples, seed {b['seed']}); a delta is significant (\\*) when its interval "
      f"excludes 0; (s) marks the same over whole segments (shown with {b['min_segments']} segments or more). olv2bench {report['olv2bench_version']}.\n\n")
    for warning in b["warnings"]:
        w(f"> Warning: {warning}\n\n")
    for p in report["protocols"]:
        rows = _scored_rows(report, p)
        w(f"## Scored entries, protocol {p}\n\n")
        w("| Entry | base | training | fusion | params | lambda | " + " | ".join(METRICS) + " |\n")
        w("|---" * (6 + len(METRICS)) + "|\n")
        col_marks = {m: marks([e["results"][p]["metrics"][m] for e in rows]) for m in METRICS}
        for i, e in enumerate(rows):
            r = e["results"][p]
            cells = []
            for m in METRICS:
                v = _f4(r["metrics"][m])
                mk = col_marks[m][i]
                v = f"**{v}**" if mk == "best" else f"<u>{v}</u>" if mk == "second" else v
                if "ci" in r:
                    v += f" {_ci(r['ci'][m])}"
                cells.append(v)
            name = e["name"] + (" (baseline)" if e["baseline"] else "")
            w(f"| {name} | {e['base_model'] or '-'} | {e['training'] or '-'} | {e['fusion'] or '-'} | "
              f"{_params(e['trainable_params'])} | {'-' if e['lambda'] is None else e['lambda']} | "
              + " | ".join(cells) + " |\n")
        w(f"\n### Change against {report['baseline']}, protocol {p}\n\n")
        w("| Entry | " + " | ".join(METRICS) + " |\n" + "|---" * (1 + len(METRICS)) + "|\n")
        for e in rows:
            if e["baseline"]:
                continue
            cells = []
            for m in METRICS:
                d = e["results"][p]["delta"][m]
                c = f"{d['abs']:+.4f} ({_pct(d['rel'])})"
                if "ci" in d:
                    c += f" {_ci(d['ci'])}" + (" \\*" if d["significant"] else "") + (
                        " (s)" if d["significant_segments"] and report["bootstrap"]["segment_marks"] else "")
                cells.append(c)
            w(f"| {e['name']} | " + " | ".join(cells) + " |\n")
        w(f"\n### Breakdowns, protocol {p}\n\n")
        w(f"Close (every point |x| <= {report['close_far_x_m']:g} m) and far lanes, GT and predictions filtered "
          "alike, topology restricted to the kept lanes:\n\n")
        w("| Entry | part | GT lanes | " + " | ".join(METRICS) + " |\n" + "|---" * (3 + len(METRICS)) + "|\n")
        for e in rows:
            for part in ("close", "far"):
                bd = e["breakdown"][p][part]
                w(f"| {e['name']} | {part} | {bd['gt_lanes']} | " + " | ".join(_f4(bd[m]) for m in METRICS) + " |\n")
        thresholds = list(rows[0]["results"][p]["lane_ap"]) if rows else []
        w("\nLane AP per threshold, and DET_t per attribute (v: vacuous, absent from GT and predictions, "
          "scored 1):\n\n")
        attrs = list(rows[0]["results"][p]["attribute_ap"]) if rows else []
        w("| Entry | " + " | ".join(f"AP@{t}" for t in thresholds) + " | " + " | ".join(attrs) + " |\n")
        w("|---" * (1 + len(thresholds) + len(attrs)) + "|\n")
        for e in rows:
            r = e["results"][p]
            cells = [_f4(r["lane_ap"][t]) for t in thresholds]
            for a in attrs:
                info = r["attribute_ap"][a]
                cells.append("1 (v)" if info["vacuous"] else _f4(info["AP"]))
            w(f"| {e['name']} | " + " | ".join(cells) + " |\n")
        w("\n")
    pub = report["published"]
    if pub["rows"]:
        w(f"## Published rows (numbers only, not rescored)\n\nSource: {pub['source'] or 'not given'}. "
          f"Protocol: {pub['protocol']}. Baseline: {pub['baseline']}.\n\n")
        w("| Model | lambda | trainable params | " + " | ".join(METRICS) + " | OLS check |\n")
        w("|---" * (4 + len(METRICS)) + "|\n")
        col_marks = {m: marks([r["metrics"][m] for r in pub["rows"]]) for m in METRICS}
        for i, r in enumerate(pub["rows"]):
            cells = []
            for m in METRICS:
                v = _f4(r["metrics"][m])
                mk = col_marks[m][i]
                v = f"**{v}**" if mk == "best" else f"<u>{v}</u>" if mk == "second" else v
                if r["relative"][m] is not None:
                    v += f" ({_pct(r['relative'][m])})"
                cells.append(v)
            chk = r["ols_check"]
            check = "ok" if chk["consistent"] else f"INCONSISTENT (four metrics give {chk['computed']:.4f})"
            w(f"| {r['name']} | {'-' if r['lambda'] is None else r['lambda']} | {r['trainable_params'] or '-'} | "
              + " | ".join(cells) + f" | {check} |\n")
        w("\n")
    return out.getvalue()


# ----------------------------------------------------------------------- CSV


def render_csv(report: Dict[str, Any]) -> str:
    out = io.StringIO()
    cols = ["kind", "name", "protocol", "synthetic", "baseline", "base_model", "training", "fusion",
            "trainable_params", "lambda"]
    for m in METRICS:
        cols += [m, f"{m}_ci_lo", f"{m}_ci_hi", f"{m}_delta", f"{m}_rel", f"{m}_delta_ci_lo", f"{m}_delta_ci_hi",
                 f"{m}_significant", f"{m}_significant_segments"]
    cols.append("ols_consistent")
    wr = csv.DictWriter(out, fieldnames=cols, lineterminator="\n")
    wr.writeheader()
    num = lambda x: "" if x is None else repr(float(x))  # noqa: E731
    for p in report["protocols"]:
        for e in _scored_rows(report, p):
            r = e["results"][p]
            row = {"kind": "scored", "name": e["name"], "protocol": p, "synthetic": report["synthetic"],
                   "baseline": e["baseline"], "base_model": e["base_model"], "training": e["training"],
                   "fusion": e["fusion"], "trainable_params": e["trainable_params"] or "",
                   "lambda": num(e["lambda"]), "ols_consistent": ""}
            for m in METRICS:
                row[m] = num(r["metrics"][m])
                ci = r.get("ci", {}).get(m)
                row[f"{m}_ci_lo"], row[f"{m}_ci_hi"] = (num(ci[0]), num(ci[1])) if ci else ("", "")
                d = r.get("delta", {}).get(m)
                row[f"{m}_delta"] = num(d["abs"]) if d else ""
                row[f"{m}_rel"] = num(d["rel"]) if d else ""
                dci = d.get("ci") if d else None
                row[f"{m}_delta_ci_lo"], row[f"{m}_delta_ci_hi"] = (num(dci[0]), num(dci[1])) if dci else ("", "")
                row[f"{m}_significant"] = d.get("significant", "") if d else ""
                row[f"{m}_significant_segments"] = d.get("significant_segments", "") if d else ""
            wr.writerow(row)
    for r in report["published"]["rows"]:
        row = {c: "" for c in cols}
        row.update({"kind": "published", "name": r["name"], "protocol": report["published"]["protocol"],
                    "synthetic": False, "baseline": r["baseline"], "trainable_params": r["trainable_params"],
                    "lambda": num(r["lambda"]), "ols_consistent": r["ols_check"]["consistent"]})
        for m in METRICS:
            row[m] = num(r["metrics"][m])
            row[f"{m}_rel"] = num(r["relative"][m])
        wr.writerow(row)
    return out.getvalue()


# --------------------------------------------------------------------- LaTeX


def latex_table(rows: Sequence[Dict[str, Any]], caption: str, label: str, extra_cols=True) -> str:
    """A booktabs table: 4 decimals, best in \\textbf, second in \\underline (ties alike).

    ``rows``: ``{"name", "lambda", "params", "metrics"}`` dicts.
    """
    col_marks = {m: marks([r["metrics"][m] for r in rows]) for m in METRICS}
    lines = ["\\begin{table}[t]", "\\centering", f"\\caption{{{caption}}}", f"\\label{{{label}}}",
             "\\begin{tabular}{l" + ("cc" if extra_cols else "") + "c" * len(METRICS) + "}", "\\toprule",
             "Model" + (" & $\\lambda$ & Trainable params" if extra_cols else "") + " & "
             + " & ".join(LATEX_NAMES[m] for m in METRICS) + " \\\\", "\\midrule"]
    for i, r in enumerate(rows):
        cells = []
        for m in METRICS:
            v = f"{r['metrics'][m]:.4f}"
            mk = col_marks[m][i]
            cells.append(f"\\textbf{{{v}}}" if mk == "best" else f"\\underline{{{v}}}" if mk == "second" else v)
        lam = "-" if r.get("lambda") is None else f"{r['lambda']:g}"
        name = _tex_escape(r["name"])
        lines.append(name + (f" & {lam} & {_tex_escape(r.get('params', '-'))}" if extra_cols else "") + " & "
                     + " & ".join(cells) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}", "\\end{table}"]
    return "\n".join(lines) + "\n"


def _tex_escape(s: str) -> str:
    rep = {"\\": "\\textbackslash{}", "&": "\\&", "%": "\\%", "$": "\\$", "#": "\\#", "_": "\\_", "{": "\\{",
           "}": "\\}", "~": "\\textasciitilde{}", "^": "\\textasciicircum{}"}
    return "".join(rep.get(c, c) for c in str(s)).replace("lambda", "$\\lambda$")


def render_latex(report: Dict[str, Any]) -> str:
    parts = ["% Generated by olv2bench " + report["olv2bench_version"] + "; needs \\usepackage{booktabs}.\n"]
    syn = " Synthetic demo entries, not results." if report["synthetic"] else ""
    for p in report["protocols"]:
        rows = [{"name": e["name"] + (" (baseline)" if e["baseline"] else ""), "lambda": e["lambda"],
                 "params": _params(e["trainable_params"]), "metrics": e["results"][p]["metrics"]}
                for e in _scored_rows(report, p)]
        if rows:
            parts.append(latex_table(rows, f"{report['title']}: scored entries, protocol {p}.{syn}",
                                     f"tab:olv2bench-{p.replace('.', '')}"))
    pub = report["published"]
    if pub["rows"]:
        rows = [{"name": r["name"], "lambda": r["lambda"], "params": r["trainable_params"] or "-",
                 "metrics": r["metrics"]} for r in pub["rows"]]
        parts.append(latex_table(rows, f"Published results ({pub['source'] or 'source not given'}; protocol "
                                       f"{pub['protocol']}).", "tab:olv2bench-published"))
    return "\n".join(parts)


# ---------------------------------------------------------------------- HTML

_SORT_JS = """
function sortTable(th) {
  var table = th.closest('table'), idx = Array.prototype.indexOf.call(th.parentNode.children, th);
  var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
  var asc = th.getAttribute('data-dir') !== 'asc';
  rows.sort(function (a, b) {
    var x = a.cells[idx].getAttribute('data-v') || a.cells[idx].textContent;
    var y = b.cells[idx].getAttribute('data-v') || b.cells[idx].textContent;
    var nx = parseFloat(x), ny = parseFloat(y);
    var c = (!isNaN(nx) && !isNaN(ny)) ? nx - ny : x.localeCompare(y);
    return asc ? c : -c;
  });
  rows.forEach(function (r) { body.appendChild(r); });
  th.setAttribute('data-dir', asc ? 'asc' : 'desc');
}
"""


def _html_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """``rows``: cells as ``(text, sort_value, css_class)`` or plain text."""
    h = ["<table><thead><tr>"]
    h += [f'<th onclick="sortTable(this)" title="click to sort">{html.escape(x)}</th>' for x in headers]
    h.append("</tr></thead><tbody>")
    for row in rows:
        h.append("<tr>")
        for cell in row:
            text, value, cls = cell if isinstance(cell, tuple) else (str(cell), None, "")
            attrs = (f' data-v="{value}"' if value is not None else "") + (f' class="{cls}"' if cls else "")
            h.append(f"<td{attrs}>{html.escape(text)}</td>")
        h.append("</tr>")
    h.append("</tbody></table>")
    return "".join(h)


def render_html(report: Dict[str, Any]) -> str:
    body = [f"<h1>{html.escape(report['title'])}</h1>"]
    if report["synthetic"]:
        body.append(f'<p class="warn">{html.escape(_label(report))}</p>')
    if report["note"]:
        body.append(f"<p>{html.escape(report['note'])}</p>")
    g, b = report["ground_truth"], report["bootstrap"]
    body.append(f"<p>Ground truth {html.escape(g['path'])}: {g['frames']} frames, {g['segments']} segment(s). "
                f"Baseline {html.escape(report['baseline'])}. 95% paired bootstrap over frames, {b['resamples']} "
                f"resamples, seed {b['seed']}; * significant, (s) significant over segments.</p>")
    for warning in b["warnings"]:
        body.append(f'<p class="warn">Warning: {html.escape(warning)}</p>')
    for p in report["protocols"]:
        rows_in = _scored_rows(report, p)
        col_marks = {m: marks([e["results"][p]["metrics"][m] for e in rows_in]) for m in METRICS}
        rows = []
        for i, e in enumerate(rows_in):
            r = e["results"][p]
            row = [e["name"] + (" (baseline)" if e["baseline"] else ""), e["training"] or "-", e["fusion"] or "-",
                   (_params(e["trainable_params"]), e["trainable_params"] or 0, "")]
            for m in METRICS:
                text = _f4(r["metrics"][m]) + (" " + _ci(r["ci"][m]) if "ci" in r else "")
                row.append((text, r["metrics"][m], col_marks[m][i]))
            d = r.get("delta", {}).get("OLS")
            row.append((f"{d['abs']:+.4f}" + (" *" if d.get("significant") else "") if d else "-",
                        d["abs"] if d else 0, ""))
            rows.append(row)
        body.append(f"<h2>Scored entries, protocol {p}</h2>")
        body.append(_html_table(["Entry", "training", "fusion", "params"] + list(METRICS) + ["dOLS"], rows))
    pub = report["published"]
    if pub["rows"]:
        col_marks = {m: marks([r["metrics"][m] for r in pub["rows"]]) for m in METRICS}
        rows = []
        for i, r in enumerate(pub["rows"]):
            row = [r["name"], "-" if r["lambda"] is None else f"{r['lambda']:g}", r["trainable_params"] or "-"]
            row += [(_f4(r["metrics"][m]), r["metrics"][m], col_marks[m][i]) for m in METRICS]
            row.append("ok" if r["ols_check"]["consistent"] else "inconsistent")
            rows.append(row)
        body.append(f"<h2>Published rows (protocol {html.escape(pub['protocol'])})</h2>"
                    f"<p>Source: {html.escape(pub['source'] or 'not given')}. Numbers only, not rescored.</p>")
        body.append(_html_table(["Model", "lambda", "params"] + list(METRICS) + ["OLS check"], rows))
    style = ("body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;margin:1em 0}"
             "td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}th{cursor:pointer;background:#f4f4f4}"
             "td:first-child{text-align:left}.best{font-weight:bold}.second{text-decoration:underline}"
             ".warn{color:#a40000;font-weight:bold}")
    return ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>" + html.escape(report["title"])
            + f"</title><style>{style}</style><script>{_SORT_JS}</script></head><body>\n" + "\n".join(body)
            + "\n</body></html>\n")


# ----------------------------------------------------------------------- PNG


def render_png(report: Dict[str, Any], path: str) -> bool:
    """A chart of every metric with its interval; False when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    protos = report["protocols"]
    fig, axes = plt.subplots(len(protos), 1, figsize=(11, 3.6 * len(protos)), squeeze=False)
    for ax, p in zip(axes[:, 0], protos):
        rows = _scored_rows(report, p)
        n = len(rows)
        width = 0.8 / max(n, 1)
        for i, e in enumerate(rows):
            r = e["results"][p]
            xs = [k + (i - (n - 1) / 2) * width for k in range(len(METRICS))]
            ys = [r["metrics"][m] for m in METRICS]
            if "ci" in r:
                err = [[y - r["ci"][m][0] for m, y in zip(METRICS, ys)], [r["ci"][m][1] - y for m, y in zip(METRICS, ys)]]
                err = [[max(v, 0) for v in side] for side in err]
            else:
                err = None
            ax.errorbar(xs, ys, yerr=err, fmt="o", ms=3, capsize=2, label=e["name"])
        ax.set_xticks(range(len(METRICS)))
        ax.set_xticklabels(METRICS)
        ax.set_ylim(0, 1)
        ax.set_title(f"{report['title']} — protocol {p}" + (" (SYNTHETIC DEMO, not results)" if report["synthetic"] else ""),
                     fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=6, ncol=5, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)
    return True


def write_outputs(report: Dict[str, Any], folder: str) -> List[str]:
    """Write every output into ``folder``; returns the paths written."""
    written = []

    def put(name: str, text: str) -> None:
        path = os.path.join(folder, name)
        with open(path + ".part", "w", newline="") as fh:
            fh.write(text)
        os.replace(path + ".part", path)
        written.append(path)

    put("LEADERBOARD.md", render_markdown(report))
    put("leaderboard.csv", render_csv(report))
    put("leaderboard.json", json.dumps(report, indent=2, sort_keys=False) + "\n")
    put("leaderboard.tex", render_latex(report))
    put("leaderboard.html", render_html(report))
    png = os.path.join(folder, "leaderboard.png")
    if render_png(report, png):
        written.append(png)
    return written
