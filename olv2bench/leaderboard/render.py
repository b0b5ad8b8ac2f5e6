"""Render a leaderboard report: Markdown, CSV, JSON, LaTeX, HTML and a PNG chart.

Every renderer is a pure function of the report (no clock, no randomness),
so two runs write identical files.

Every string that comes from the manifest or a submission (titles, names,
metadata, sources) is escaped for the format it lands in, so a hostile name
stays text:

* LaTeX: the ten special characters, ``<``, ``>`` and ``|`` become commands or
  escapes, brackets are braced (a row starting with ``[`` would be read as the
  optional argument of the previous ``\\\\``), line breaks and control
  characters become spaces; ``\\input``,
  ``\\write18``, ``$...$`` and ``^^`` sequences print as text (captions included).
* Markdown: backslash escapes for every character with a meaning inline
  (including ``|``, ``<``, ``>``, ``&`` and ``$``), and for block markers at the
  start of a text; line breaks become spaces, so no name can start a table row
  or carry HTML.
* CSV: a text cell is put on one line (control characters become spaces), and
  one that starts with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return is
  prefixed with ``'`` (OWASP's advice against formula injection). Numeric columns are written by olv2bench from numbers (``repr``
  of a float, so ``-0.01`` stays a number) and are never prefixed.
* HTML: every text and attribute value through :func:`html.escape`; the sort
  script reads cells with ``textContent`` and writes no markup.
* PNG: names and titles are drawn as plain text (mathtext is off), so
  ``$...$`` neither renders math nor fails.
"""

from __future__ import annotations

import csv
import html
import io
import json
import os
import re
import unicodedata
from typing import Any, Dict, List, Optional, Sequence

from ..constants import METRIC_NAMES
from ..errors import InputError, spreadsheet_safe
from ..tasks import task_spec
from .store import write_all_atomic

__all__ = ["write_outputs", "PNG_NAME", "render_markdown", "render_csv", "render_latex", "render_html", "render_png", "marks",
           "latex_table", "tex_escape", "md_escape", "csv_text", "OUTPUT_FILES"]

LATEX_NAMES = {"DET_l": "DET$_l$", "DET_a": "DET$_a$", "DET_t": "DET$_t$", "TOP_ll": "TOP$_{ll}$",
               "TOP_lt": "TOP$_{lt}$", "OLS": "OLS", "OLUS": "OLUS"}
#: The files :func:`write_outputs` writes (the PNG only with matplotlib).
OUTPUT_FILES = ("LEADERBOARD.md", "leaderboard.csv", "leaderboard.json", "leaderboard.tex", "leaderboard_wide.tex",
                "leaderboard.html", "leaderboard.png")


def _f4(x: Optional[float]) -> str:
    return "-" if x is None else f"{x:.4f}"


def _pct(x: Optional[float]) -> str:
    return "-" if x is None else f"{100 * x:+.1f}%"


def _ci(ci: Optional[Sequence[float]]) -> str:
    return "" if not ci else f"[{ci[0]:.4f}, {ci[1]:.4f}]"


def _lam(x: Optional[float]) -> str:
    return "-" if x is None else f"{x:g}"


def _one_line(s: Any) -> str:
    """``s`` as one line of text: line breaks, tabs and other control or format characters become spaces."""
    out = []
    for c in str(s):
        cat = unicodedata.category(c)
        out.append(" " if cat in ("Cc", "Cf", "Zl", "Zp", "Cs") else c)
    return re.sub(r"\s+", " ", "".join(out)).strip()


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


def _metrics(report: Dict[str, Any]) -> List[str]:
    """The report's metric columns: its task's metrics, the overall score (OLS or OLUS) last."""
    return list(report["metrics"])


# ------------------------------------------------------------------ Markdown

#: Characters with an inline meaning in GitHub-flavoured Markdown (HTML, entities, links, emphasis, code,
#: strike-through, math, table cells).
_MD_INLINE = frozenset("\\`*_[]<>|~$&")


def md_escape(s: Any, line_start: bool = False) -> str:
    """``s`` as inert Markdown text on one line (GitHub-flavoured: no HTML, link, emphasis, math or table cell).

    ``line_start``: the text begins a line, so block markers (list, heading, setext underline) are escaped too.
    """
    text = "".join("\\" + c if c in _MD_INLINE else c for c in _one_line(s))
    if not line_start:
        return text
    if text[:1] in ("+", "-", "=", "#"):
        return "\\" + text
    return re.sub(r"^([0-9]+)([.)])", r"\1\\\2", text)  # an ordered list


def _md_or_dash(s: Any) -> str:
    return md_escape(s) if s else "-"


def render_markdown(report: Dict[str, Any]) -> str:
    out = io.StringIO()
    w = out.write
    metrics = _metrics(report)
    w(f"# {md_escape(report['title'])}\n\n")
    if report["synthetic"]:
        w(f"> **{_label(report)}**\n\n")
    if report["note"]:
        w(md_escape(report["note"], line_start=True) + "\n\n")
    g = report["ground_truth"]
    b = report["bootstrap"]
    base_name = md_escape(report["baseline"])
    w(f"Ground truth: {md_escape(g['path'])}, {g['frames']} frames in {g['segments']} segment(s). "
      f"Baseline: **{base_name}**. Intervals: 95% paired bootstrap over frames "
      f"({b['resamples']} resamples, seed {b['seed']}); a delta is significant (\\*) when its interval "
      f"excludes 0; (s) marks the same over whole segments (shown with {b['min_segments']} segments or more). "
      f"olv2bench {md_escape(report['olv2bench_version'])}.\n\n")
    for warning in b["warnings"]:
        w(f"> Warning: {md_escape(warning)}\n\n")
    for p in report["protocols"]:
        rows = _scored_rows(report, p)
        w(f"## Scored entries, protocol {md_escape(p)}\n\n")
        w("| Entry | base | training | fusion | params | lambda | " + " | ".join(metrics) + " |\n")
        w("|---" * (6 + len(metrics)) + "|\n")
        col_marks = {m: marks([e["results"][p]["metrics"][m] for e in rows]) for m in metrics}
        for i, e in enumerate(rows):
            r = e["results"][p]
            cells = []
            for m in metrics:
                v = _f4(r["metrics"][m])
                mk = col_marks[m][i]
                v = f"**{v}**" if mk == "best" else f"<u>{v}</u>" if mk == "second" else v
                if "ci" in r:
                    v += f" {_ci(r['ci'][m])}"
                cells.append(v)
            name = md_escape(e["name"]) + (" (baseline)" if e["baseline"] else "")
            w(f"| {name} | {_md_or_dash(e['base_model'])} | {_md_or_dash(e['training'])} | "
              f"{_md_or_dash(e['fusion'])} | {md_escape(e['trainable_params'])} | {_lam(e['lambda'])} | "
              + " | ".join(cells) + " |\n")
        w(f"\n### Change against {base_name}, protocol {md_escape(p)}\n\n")
        w("| Entry | " + " | ".join(metrics) + " |\n" + "|---" * (1 + len(metrics)) + "|\n")
        for e in rows:
            if e["baseline"]:
                continue
            cells = []
            for m in metrics:
                d = e["results"][p]["delta"][m]
                c = f"{d['abs']:+.4f} ({_pct(d['rel'])})"
                if "ci" in d:
                    c += f" {_ci(d['ci'])}" + (" \\*" if d["significant"] else "") + (
                        " (s)" if d["significant_segments"] and report["bootstrap"]["segment_marks"] else "")
                cells.append(c)
            w(f"| {md_escape(e['name'])} | " + " | ".join(cells) + " |\n")
        if report["breakdowns"]:
            _markdown_breakdowns(w, report, rows, p, metrics)
        _markdown_details(w, rows, p)
        w("\n")
    if "groups" in report:
        _markdown_groups(w, report, metrics)
    _markdown_published(w, report, metrics)
    return out.getvalue()


def _markdown_groups(w, report: Dict[str, Any], metrics: Sequence[str]) -> None:
    """A table per group (city) and protocol: each entry's numbers on the group's frames alone."""
    groups = report["groups"]
    w(f"## Groups ({md_escape(groups['source'])})\n\n")
    w("Each group of frames scored on its own, as if it were the whole set. Intervals: 95% bootstrap over the "
      "group's segments (whole segments resampled); with few segments they are wide, and with one segment "
      "there is nothing to resample.\n\n")
    for part in groups["parts"]:
        few = " (few segments: read the intervals with care)" if part["few_segments"] else ""
        for p in report["protocols"]:
            w(f"### Group {md_escape(part['label'])}, protocol {md_escape(p)}: {part['frames']} frame(s), "
              f"{part['segments']} segment(s){few}\n\n")
            w("| Entry | " + " | ".join(metrics) + " |\n" + "|---" * (1 + len(metrics)) + "|\n")
            for e in _scored_rows(report, p):
                block = part["entries"][e["name"]][p]
                cells = [_f4(block["metrics"][m]) + (f" {_ci(block['ci_segments'][m])}" if "ci_segments" in block
                                                       else "") for m in metrics]
                w(f"| {md_escape(e['name'])} | " + " | ".join(cells) + " |\n")
            w("\n")


def _markdown_breakdowns(w, report: Dict[str, Any], rows: Sequence[Dict[str, Any]], p: str,
                         metrics: Sequence[str]) -> None:
    """The breakdown table of protocol ``p``: close/far, intersection, segments, with the task's GT counts."""
    spec = task_spec(report["task"])
    counts = spec.breakdown_counts
    w(f"\n### Breakdowns, protocol {md_escape(p)}\n\n")
    w(spec.breakdowns_note_md.format(x=f"{report['close_far_x_m']:g}") + "\n\n")
    w("| Entry | part | " + "".join(f"{h} | " for _, h in counts) + " | ".join(metrics) + " |\n"
      + "|---" * (2 + len(counts) + len(metrics)) + "|\n")
    for e in rows:
        for part, bd in e["breakdown"][p].items():
            w(f"| {md_escape(e['name'])} | {md_escape(part)} | " + "".join(f"{bd[k]} | " for k, _ in counts)
              + " | ".join(_f4(bd[m]) for m in metrics) + " |\n")


def _markdown_details(w, rows: Sequence[Dict[str, Any]], p: str) -> None:
    """APs per lane threshold, per area category and threshold (lane segments) and per attribute."""
    thresholds = list(rows[0]["results"][p]["lane_ap"]) if rows else []
    area_ap = rows[0]["results"][p].get("area_ap", {}) if rows else {}
    areas = [(c, t) for c, info in area_ap.items() for t in info["AP"]]
    attrs = list(rows[0]["results"][p]["attribute_ap"]) if rows else []
    if not (thresholds or areas or attrs):  # a task without lanes, areas or traffic elements (a plug-in)
        return
    w("\nLane AP per threshold, " + ("area AP per category and Chamfer threshold, " if areas else "")
      + "and DET_t per attribute (v: vacuous, absent from GT and predictions, scored 1):\n\n")
    w("| Entry | " + " | ".join(f"AP@{md_escape(t)}" for t in thresholds) + " | "
      + "".join(f"{md_escape(c)}@{md_escape(t)} | " for c, t in areas)
      + " | ".join(md_escape(a) for a in attrs) + " |\n")
    w("|---" * (1 + len(thresholds) + len(areas) + len(attrs)) + "|\n")
    for e in rows:
        r = e["results"][p]
        cells = [_f4(r["lane_ap"][t]) for t in thresholds]
        for c, t in areas:
            info = r["area_ap"][c]
            cells.append("1 (v)" if info["vacuous"] else _f4(info["AP"][t]))
        for a in attrs:
            info = r["attribute_ap"][a]
            cells.append("1 (v)" if info["vacuous"] else _f4(info["AP"]))
        w(f"| {md_escape(e['name'])} | " + " | ".join(cells) + " |\n")


def _markdown_published(w, report: Dict[str, Any], metrics: Sequence[str]) -> None:
    """The published rows, with the check of their overall score."""
    score = metrics[-1]
    pub = report["published"]
    if pub["rows"]:
        w(f"## Published rows (numbers only, not rescored)\n\nSource: {md_escape(pub['source'] or 'not given')}. "
          f"Protocol: {md_escape(pub['protocol'])}. Baseline: {md_escape(pub['baseline'])}.\n\n")
        w("| Model | lambda | trainable params | " + " | ".join(metrics) + f" | {score} check |\n")
        w("|---" * (4 + len(metrics)) + "|\n")
        col_marks = {m: marks([r["metrics"][m] for r in pub["rows"]]) for m in metrics}
        for i, r in enumerate(pub["rows"]):
            cells = []
            for m in metrics:
                v = _f4(r["metrics"][m])
                mk = col_marks[m][i]
                v = f"**{v}**" if mk == "best" else f"<u>{v}</u>" if mk == "second" else v
                if r["relative"][m] is not None:
                    v += f" ({_pct(r['relative'][m])})"
                cells.append(v)
            chk = r["score_check"]
            check = "ok" if chk["consistent"] else (f"INCONSISTENT ({_COUNT_WORDS.get(len(metrics) - 1, 'its')} "
                                                    f"metrics give {chk['computed']:.4f})")
            w(f"| {md_escape(r['name'])} | {_lam(r['lambda'])} | {md_escape(r['trainable_params'])} | "
              + " | ".join(cells) + f" | {check} |\n")
        w("\n")


#: How the published-row check names the parts of the overall score.
_COUNT_WORDS = {4: "four", 5: "five"}


# ----------------------------------------------------------------------- CSV

def csv_text(s: Any) -> str:
    """A text cell that no spreadsheet evaluates and that stays on its row.

    Line breaks and control characters become spaces (a bare carriage return would end the row in many
    readers), then a cell that starts with a formula trigger (``=``, ``+``, ``-``, ``@``, tab, carriage
    return) gets a ``'`` in front, as OWASP advises.
    """
    return spreadsheet_safe("" if s is None else _one_line(s))


def render_csv(report: Dict[str, Any]) -> str:
    """One row per scored entry and protocol, then one per published row.

    Text columns (``kind``, ``name``, ``protocol``, ``base_model``, ``training``, ``fusion``,
    ``trainable_params``) go through :func:`csv_text`; every other column is a number or a boolean
    written by olv2bench, never prefixed.
    """
    out = io.StringIO()
    metrics = _metrics(report)
    consistent = f"{metrics[-1].lower()}_consistent"  # ols_consistent, olus_consistent
    cols = ["kind", "name", "protocol", "synthetic", "baseline", "base_model", "training", "fusion",
            "trainable_params", "trainable_params_count", "lambda"]
    for m in metrics:
        cols += [m, f"{m}_ci_lo", f"{m}_ci_hi", f"{m}_delta", f"{m}_rel", f"{m}_delta_ci_lo", f"{m}_delta_ci_hi",
                 f"{m}_significant", f"{m}_significant_segments"]
    cols.append(consistent)
    wr = csv.DictWriter(out, fieldnames=cols, lineterminator="\n")
    wr.writeheader()
    num = lambda x: "" if x is None else repr(float(x))  # noqa: E731
    count = lambda x: "" if x is None else str(int(x))  # noqa: E731
    params = lambda r: "" if r["trainable_params_count"] is None else csv_text(r["trainable_params"])  # noqa: E731
    for p in report["protocols"]:
        for e in _scored_rows(report, p):
            r = e["results"][p]
            row = {"kind": "scored", "name": csv_text(e["name"]), "protocol": csv_text(p),
                   "synthetic": report["synthetic"], "baseline": e["baseline"],
                   "base_model": csv_text(e["base_model"]), "training": csv_text(e["training"]),
                   "fusion": csv_text(e["fusion"]), "trainable_params": params(e),
                   "trainable_params_count": count(e["trainable_params_count"]), "lambda": num(e["lambda"]),
                   consistent: ""}
            for m in metrics:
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
        row.update({"kind": "published", "name": csv_text(r["name"]), "protocol": csv_text(report["published"]["protocol"]),
                    "synthetic": False, "baseline": r["baseline"], "trainable_params": params(r),
                    "trainable_params_count": count(r["trainable_params_count"]), "lambda": num(r["lambda"]),
                    consistent: r["score_check"]["consistent"]})
        for m in metrics:
            row[m] = num(r["metrics"][m])
            row[f"{m}_rel"] = num(r["relative"][m])
        wr.writerow(row)
    return out.getvalue()


# --------------------------------------------------------------------- LaTeX

_TEX = {"\\": "\\textbackslash{}", "&": "\\&", "%": "\\%", "$": "\\$", "#": "\\#", "_": "\\_", "{": "\\{",
        "}": "\\}", "~": "\\textasciitilde{}", "^": "\\textasciicircum{}", "<": "\\textless{}",
        ">": "\\textgreater{}", "|": "\\textbar{}", "[": "{[}", "]": "{]}"}


def tex_escape(s: Any) -> str:
    """``s`` as inert LaTeX text on one line; the word ``lambda`` is set as the Greek letter."""
    text = "".join(_TEX.get(c, c) for c in _one_line(s))
    return re.sub(r"\blambda\b", lambda m: "$\\lambda$", text)


def latex_table(rows: Sequence[Dict[str, Any]], caption: str, label: str, extra_cols: bool = True,
                wide: bool = False, metrics: Sequence[str] = METRIC_NAMES) -> str:
    """A booktabs table: 4 decimals, best in \\textbf, second in \\underline (ties alike).

    ``rows``: ``{"name", "lambda", "params", "metrics"}`` dicts, optionally ``"ci"`` (metric -> [lo, hi])
    and ``"baseline"`` (marked with a dagger); every string in them, and ``caption``, is user text and escaped
    here. ``wide=False`` gives a ``table`` that fits ``\\columnwidth`` of a two-column paper (the model and
    the five metrics, ``\\small``: 225 pt wide with the demo's names, ``article`` has 229.5 pt; six metrics
    (the lane-segment task's) in ``\\footnotesize``, 2 pt apart, which fit with every value in bold);
    ``wide=True`` a ``table*`` across both columns that adds lambda and the trainable parameters
    (``extra_cols``) and each metric's interval under its value. ``metrics``: the columns (the task's
    metrics, :func:`~olv2bench.constants.task_metrics`; default the centerline task's five).
    """
    metrics = list(metrics)
    roomy = wide or len(metrics) <= len(METRIC_NAMES)  # six metrics in a column: a smaller font, tighter
    col_marks = {m: marks([r["metrics"][m] for r in rows]) for m in metrics}
    any_ci = wide and any(r.get("ci") for r in rows)
    extra_cols = extra_cols and wide
    env = "table*" if wide else "table"
    spec = "@{}l" + ("cr" if extra_cols else "") + "c" * len(metrics) + "@{}"
    dagger = " $^\\dagger$: baseline." if any(r.get("baseline") for r in rows) else ""
    lines = [f"\\begin{{{env}}}[t]", "\\centering", "\\caption{" + tex_escape(caption) + dagger + "}",
             f"\\label{{{label}}}", "\\small" if roomy else "\\footnotesize",
             "\\setlength{\\tabcolsep}{" + ("4pt" if wide else "3pt" if roomy else "2pt") + "}",
             f"\\begin{{tabular}}{{{spec}}}", "\\toprule",
             "Model" + (" & $\\lambda$ & Params" if extra_cols else "") + " & "
             + " & ".join(LATEX_NAMES.get(m) or tex_escape(m) for m in metrics) + " \\\\", "\\midrule"]
    for i, r in enumerate(rows):
        cells = []
        for m in metrics:
            v = f"{r['metrics'][m]:.4f}"
            mk = col_marks[m][i]
            cells.append(f"\\textbf{{{v}}}" if mk == "best" else f"\\underline{{{v}}}" if mk == "second" else v)
        name = tex_escape(r["name"]) + ("$^\\dagger$" if r.get("baseline") else "")
        extra = f" & {_lam(r.get('lambda'))} & {tex_escape(r.get('params') or '-')}" if extra_cols else ""
        lines.append(name + extra + " & " + " & ".join(cells) + " \\\\")
        if any_ci:
            ci = r.get("ci") or {}
            sub = ["{\\scriptsize" + (f" [{ci[m][0]:.4f}, {ci[m][1]:.4f}]" if m in ci else "") + "}" for m in metrics]
            lines.append(("& & " if extra_cols else "") + " & " + " & ".join(sub) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}", f"\\end{{{env}}}"]
    return "\n".join(lines) + "\n"


def render_latex(report: Dict[str, Any], wide: bool = False) -> str:
    """Every table of the report as LaTeX (``wide``: ``table*`` versions with intervals, see :func:`latex_table`)."""
    kind = ("table* versions with 95% intervals" if wide else "tables that fit \\columnwidth")
    parts = [f"% Generated by olv2bench {report['olv2bench_version']}: {kind}; needs \\usepackage{{booktabs}}.\n"]
    syn = " Synthetic demo entries, not results." if report["synthetic"] else ""
    suffix = "-wide" if wide else ""
    for p in report["protocols"]:
        rows = [{"name": e["name"], "baseline": e["baseline"], "lambda": e["lambda"], "params": e["trainable_params"],
                 "metrics": e["results"][p]["metrics"], "ci": e["results"][p].get("ci")}
                for e in _scored_rows(report, p)]
        if rows:
            iv = (" Under each value its 95% paired-bootstrap interval over frames." if wide and rows[0]["ci"] else "")
            parts.append(latex_table(rows, f"{report['title']}: scored entries, protocol {p}.{iv}{syn}",
                                     f"tab:olv2bench-{p.replace('.', '')}{suffix}", wide=wide,
                                     metrics=_metrics(report)))
    pub = report["published"]
    if pub["rows"]:
        rows = [{"name": r["name"], "baseline": r["baseline"], "lambda": r["lambda"], "params": r["trainable_params"],
                 "metrics": r["metrics"]} for r in pub["rows"]]
        parts.append(latex_table(rows, f"Published results ({pub['source'] or 'source not given'}; protocol "
                                       f"{pub['protocol']}).", f"tab:olv2bench-published{suffix}",
                                 wide=wide, metrics=_metrics(report)))
    return "\n".join(parts)


# ---------------------------------------------------------------------- HTML

#: The click-to-sort script of every HTML table olv2bench writes (reads only ``textContent`` and ``data-v``).
SORT_SCRIPT = """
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


def _esc(s: Any) -> str:
    return html.escape(_one_line(s), quote=True)


def _html_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """``rows``: cells as ``(text, sort_value, css_class)`` or plain text; everything is escaped here."""
    h = ["<table><thead><tr>"]
    h += [f'<th onclick="sortTable(this)" title="click to sort">{_esc(x)}</th>' for x in headers]
    h.append("</tr></thead><tbody>")
    for row in rows:
        h.append("<tr>")
        for cell in row:
            text, value, cls = cell if isinstance(cell, tuple) else (str(cell), None, "")
            attrs = (f' data-v="{_esc(value)}"' if value is not None else "") + (f' class="{_esc(cls)}"' if cls else "")
            h.append(f"<td{attrs}>{_esc(text)}</td>")
        h.append("</tr>")
    h.append("</tbody></table>")
    return "".join(h)


def render_html(report: Dict[str, Any]) -> str:
    metrics = _metrics(report)
    score = metrics[-1]  # the ranking key: OLS or OLUS
    body = [f"<h1>{_esc(report['title'])}</h1>"]
    if report["synthetic"]:
        body.append(f'<p class="warn">{_esc(_label(report))}</p>')
    if report["note"]:
        body.append(f"<p>{_esc(report['note'])}</p>")
    g, b = report["ground_truth"], report["bootstrap"]
    body.append(f"<p>Ground truth {_esc(g['path'])}: {g['frames']} frames, {g['segments']} segment(s). "
                f"Baseline {_esc(report['baseline'])}. 95% paired bootstrap over frames, {b['resamples']} "
                f"resamples, seed {b['seed']}; * significant, (s) significant over segments.</p>")
    for warning in b["warnings"]:
        body.append(f'<p class="warn">Warning: {_esc(warning)}</p>')
    for p in report["protocols"]:
        rows_in = _scored_rows(report, p)
        col_marks = {m: marks([e["results"][p]["metrics"][m] for e in rows_in]) for m in metrics}
        rows = []
        for i, e in enumerate(rows_in):
            r = e["results"][p]
            row = [e["name"] + (" (baseline)" if e["baseline"] else ""), e["training"] or "-", e["fusion"] or "-",
                   (e["trainable_params"], e["trainable_params_count"] or 0, "")]
            for m in metrics:
                text = _f4(r["metrics"][m]) + (" " + _ci(r["ci"][m]) if "ci" in r else "")
                row.append((text, r["metrics"][m], col_marks[m][i]))
            d = r.get("delta", {}).get(score)
            row.append((f"{d['abs']:+.4f}" + (" *" if d.get("significant") else "") if d else "-",
                        d["abs"] if d else 0, ""))
            rows.append(row)
        body.append(f"<h2>Scored entries, protocol {_esc(p)}</h2>")
        body.append(_html_table(["Entry", "training", "fusion", "params"] + list(metrics) + [f"d{score}"], rows))
    body += _html_groups(report, metrics)
    pub = report["published"]
    if pub["rows"]:
        col_marks = {m: marks([r["metrics"][m] for r in pub["rows"]]) for m in metrics}
        rows = []
        for i, r in enumerate(pub["rows"]):
            row = [r["name"], _lam(r["lambda"]), (r["trainable_params"], r["trainable_params_count"] or 0, "")]
            row += [(_f4(r["metrics"][m]), r["metrics"][m], col_marks[m][i]) for m in metrics]
            row.append("ok" if r["score_check"]["consistent"] else "inconsistent")
            rows.append(row)
        body.append(f"<h2>Published rows (protocol {_esc(pub['protocol'])})</h2>"
                    f"<p>Source: {_esc(pub['source'] or 'not given')}. Numbers only, not rescored.</p>")
        body.append(_html_table(["Model", "lambda", "params"] + list(metrics) + [f"{score} check"], rows))
    style = ("body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;margin:1em 0}"
             "td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}th{cursor:pointer;background:#f4f4f4}"
             "td:first-child{text-align:left}.best{font-weight:bold}.second{text-decoration:underline}"
             ".warn{color:#a40000;font-weight:bold}")
    return ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>" + _esc(report["title"])
            + f"</title><style>{style}</style><script>{SORT_SCRIPT}</script></head><body>\n" + "\n".join(body)
            + "\n</body></html>\n")


def _html_groups(report: Dict[str, Any], metrics: Sequence[str]) -> List[str]:
    """The HTML tables of :func:`_markdown_groups` (none without groups)."""
    if "groups" not in report:
        return []
    groups = report["groups"]
    body = [f"<h2>Groups ({_esc(groups['source'])})</h2><p>Each group of frames scored on its own; intervals: 95% "
            "bootstrap over the group's segments (wide with few segments).</p>"]
    for part in groups["parts"]:
        for p in report["protocols"]:
            rows = []
            for e in _scored_rows(report, p):
                block = part["entries"][e["name"]][p]
                rows.append([e["name"]] + [(_f4(block["metrics"][m]) + (" " + _ci(block["ci_segments"][m])
                                                                       if "ci_segments" in block else ""),
                                            block["metrics"][m], "") for m in metrics])
            few = " (few segments)" if part["few_segments"] else ""
            body.append(f"<h3>Group {_esc(part['label'])}, protocol {_esc(p)}: {part['frames']} frame(s), "
                        f"{part['segments']} segment(s){_esc(few)}</h3>")
            body.append(_html_table(["Entry"] + list(metrics), rows))
    return body


# ----------------------------------------------------------------------- PNG


def render_png(report: Dict[str, Any]) -> Optional[bytes]:
    """A chart of every metric with its interval, as PNG bytes; None when matplotlib is missing.

    Names and titles are drawn as plain text (no mathtext).
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    protos = report["protocols"]
    metrics = _metrics(report)
    fig, axes = plt.subplots(len(protos), 1, figsize=(11, 3.6 * len(protos)), squeeze=False)
    try:
        for ax, p in zip(axes[:, 0], protos):
            rows = _scored_rows(report, p)
            n = len(rows)
            width = 0.8 / max(n, 1)
            for i, e in enumerate(rows):
                r = e["results"][p]
                xs = [k + (i - (n - 1) / 2) * width for k in range(len(metrics))]
                ys = [r["metrics"][m] for m in metrics]
                if "ci" in r:
                    err = [[y - r["ci"][m][0] for m, y in zip(metrics, ys)],
                           [r["ci"][m][1] - y for m, y in zip(metrics, ys)]]
                    err = [[max(v, 0) for v in side] for side in err]
                else:
                    err = None
                # a label starting with "_" would be left out of the legend: a space keeps it
                name = _one_line(e["name"])
                ax.errorbar(xs, ys, yerr=err, fmt="o", ms=3, capsize=2, label=" " + name if name.startswith("_") else name)
            ax.set_xticks(range(len(metrics)))
            ax.set_xticklabels(metrics)
            ax.set_ylim(0, 1)
            title = ax.set_title(f"{_one_line(report['title'])} — protocol {p}"
                                 + (" (SYNTHETIC DEMO, not results)" if report["synthetic"] else ""), fontsize=9)
            _plain(title)
            ax.grid(axis="y", alpha=0.3)
            if rows:
                for text in ax.legend(fontsize=6, ncol=5, loc="upper right").get_texts():
                    _plain(text)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
    finally:
        plt.close(fig)
    return buf.getvalue()


def _plain(text) -> None:
    """Draw a matplotlib Text as it is: no mathtext (matplotlib >= 3.5), else dollar signs escaped."""
    if hasattr(text, "set_parse_math"):
        text.set_parse_math(False)
    else:  # pragma: no cover - matplotlib < 3.5
        text.set_text(text.get_text().replace("$", "\\$"))


#: The chart's file name (written only where matplotlib is installed).
PNG_NAME = "leaderboard.png"


def write_outputs(report: Dict[str, Any], folder: str) -> List[str]:
    """Write every output into ``folder``; returns the paths written.

    All files are rendered, then written to temporary files, then renamed into place, so a failure
    (missing folder, disk full, permission denied: InputError) leaves the previous outputs as they were.
    Without matplotlib there is no chart, and a chart left by an earlier run is removed (it would
    show other numbers).
    """
    files = [("LEADERBOARD.md", render_markdown(report).encode("utf-8")),
             ("leaderboard.csv", render_csv(report).encode("utf-8")),
             ("leaderboard.json", (json.dumps(report, indent=2, sort_keys=False) + "\n").encode("utf-8")),
             ("leaderboard.tex", render_latex(report).encode("utf-8")),
             ("leaderboard_wide.tex", render_latex(report, wide=True).encode("utf-8")),
             ("leaderboard.html", render_html(report).encode("utf-8"))]
    png = render_png(report)
    if png is not None:
        files.append((PNG_NAME, png))
    try:
        write_all_atomic([(os.path.join(folder, name), data) for name, data in files])
        stale = os.path.join(folder, PNG_NAME)
        if png is None and os.path.lexists(stale):
            os.remove(stale)
    except OSError as exc:
        name = os.path.basename(exc.filename) if isinstance(getattr(exc, "filename", None), str) else "the outputs"
        raise InputError(f"cannot write {name} ({exc.strerror or type(exc).__name__})", source=folder) from None
    return [os.path.join(folder, name) for name, _ in files]
