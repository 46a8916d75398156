"""``report.html``: one self-contained page with every figure and table of a demo run.

The figures are inlined as base64 PNG data URIs and the style sheet sits in the page, so the file opens from
disk, from an e-mail or behind any static server without fetching anything. It reads what the run left:
``summary.json`` (the results, :mod:`.results`), ``figures/figures.json`` and ``figures/results_figures.json``
(which figures exist, and why others were skipped), the PNGs and ``figures/retrieval_trace.csv``. A section
whose data the run does not have says so instead of disappearing.
"""

from __future__ import annotations

import base64
import csv
import html
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from .results import Rate, lifelong_curves, memory_matters, retrieval_precision, sweep_curve, variant_rates

__all__ = ["write_report", "render_report"]

CSS = """
* { box-sizing: border-box; }
body { margin: 0 auto; max-width: 1180px; padding: 16px 22px 40px; font: 14px/1.45 system-ui, -apple-system,
  "Segoe UI", sans-serif; color: #222; background: #fff; }
h1 { font-size: 22px; margin: 0 0 4px; } h2 { font-size: 18px; margin: 28px 0 6px; border-bottom: 1px solid #ddd; }
h3 { font-size: 15px; margin: 18px 0 4px; }
.meta, .note { color: #555; font-size: 13px; } .skip { color: #8a5a00; font-size: 13px; }
nav a { margin-right: 12px; color: #1f5fa8; text-decoration: none; }
figure { margin: 10px 0 18px; } figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: 13px; margin-top: 2px; }
table { border-collapse: collapse; margin: 6px 0 12px; font-size: 13px; }
th, td { border-bottom: 1px solid #e3e3e3; padding: 3px 9px; text-align: left; vertical-align: top;
  overflow-wrap: break-word; }
td.wrap { overflow-wrap: anywhere; }
th { background: #f5f5f7; white-space: nowrap; } td.num, th.num { text-align: right; white-space: nowrap; }
table.trace td { font-size: 12px; max-width: 260px; } code { font-size: 12px; }
.tw { max-width: 100%; overflow-x: auto; }
"""

FIGURE_CAPTIONS = {
    "variants": "Ablation (Table 3 protocol): success per variant with 95% CI and episodes.",
    "cross_task": "Cross-task (Fig. 3 protocol): unseen target tasks with source-task memories only.",
    "memory_matters": "Memory matters: every arm with its 95% CI and episodes; paired results under the bars.",
    "lifelong": "Lifelong: success by trial as memory accumulates, 95% bands.",
    "retrieval_precision": "Retrieval precision by stage: retrieved memories from the query's own configuration.",
    "alpha_sweep": "Impact of the base injection strength alpha_0 (App. D.1a), 95% CI per point.",
    "latency": "Retrieval latency scaling against the peers (App. D.1b), from benchmarks/results/retrieval.json.",
    "icicle": "Fig. 5(a): the consolidated memory tree; width = memories, colour = task.",
    "depth_stats": "Fig. 5(b): nodes, leaves and mean subtree size per depth.",
    "poincare": "The memory on the Poincaré disk (tangent PCA at the Lorentzian centroid).",
    "visits": "Fig. 5(c): nodes scored per query at each depth against the nodes the tree has.",
}


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _pct(v: float | None) -> str:
    return "" if v is None else f"{100 * v:.1f}%"


def _table(head: Sequence[str], rows: Iterable[Sequence[Any]], *, num: Sequence[int] = (), wrap: Sequence[int] = (),
           cls: str = "") -> str:
    """An HTML table; every cell is escaped text; ``num`` columns are right-aligned and never break,
    ``wrap`` columns may break anywhere (long ids), the others between words."""
    style = {i: "num" for i in num} | {i: "wrap" for i in wrap}

    def attr(i: int) -> str:
        return f' class="{style[i]}"' if i in style else ""

    # wrapped so that a wide table scrolls by itself on a narrow screen instead of widening the page
    out = ['<div class="tw">', f'<table class="{_e(cls)}"><tr>' if cls else "<table><tr>"]
    out += [f"<th{attr(i)}>{_e(h)}</th>" for i, h in enumerate(head)]
    out.append("</tr>")
    for row in rows:
        out.append("<tr>" + "".join(f"<td{attr(i)}>{_e(c)}</td>" for i, c in enumerate(row)) + "</tr>")
    out.append("</table></div>")
    return "".join(out)


def _rates_table(rates: Sequence[Rate], extra: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    head = ["variant", "success", "95% CI", "episodes", "std over seeds", "mean steps"]
    rows = []
    for r in rates:
        x = (extra or {}).get(r.name, {})
        rows.append([r.name, _pct(r.rate), f"{_pct(r.lo)} - {_pct(r.hi)}", r.episodes,
                     _pct(x.get("std")) if x.get("std") is not None else "",
                     f"{x['mean_steps']:.1f}" if x.get("mean_steps") is not None else ""])
    ci = {r.ci_source for r in rates}
    note = ("95% CI as given by the run." if ci == {"given"} else
            "95% CI: Wilson score interval of the success rate over the episodes.")
    return _table(head, rows, num=(1, 2, 3, 4, 5)) + f'<p class="note">{note}</p>'


def _per_task_table(summary: Mapping[str, Any], key: str) -> str:
    section = summary.get(key) or {}
    tasks: list[str] = []
    for r in section.values():
        tasks += [t for t in (r.get("per_task") or {}) if t not in tasks]
    if not tasks:
        return ""
    rows = [[t] + [_pct((r.get("per_task") or {}).get(t)) for r in section.values()] for t in tasks]
    return "<h3>Per task</h3>" + _table(["task", *section], rows, num=range(1, len(section) + 1))


FIGURE_DPI = 150  # the dpi the figures are saved at: shown at their print size (CSS has 96 px per inch)


def _img(path: Path) -> tuple[str, int]:
    """A PNG as a data URI, and its width in CSS pixels at print size."""
    data = path.read_bytes()
    width = int.from_bytes(data[16:20], "big") if data[:8] == b"\x89PNG\r\n\x1a\n" else 0
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii"), round(width * 96 / FIGURE_DPI)


class _Page:
    """Collects sections; figures are looked up by name among the run's figure files."""

    def __init__(self, figures_dir: Path, files: Mapping[str, str], skipped: Mapping[str, str]) -> None:
        self.dir, self.files, self.skipped = figures_dir, dict(files), dict(skipped)
        self.parts: list[str] = []
        self.toc: list[tuple[str, str]] = []
        self.shown: list[str] = []

    def h2(self, anchor: str, title: str) -> None:
        self.toc.append((anchor, title))
        self.parts.append(f'<h2 id="{_e(anchor)}">{_e(title)}</h2>')

    def add(self, fragment: str) -> None:
        self.parts.append(fragment)

    def figure(self, name: str) -> None:
        fname = self.files.get(name)
        path = self.dir / fname if fname else None
        if path is not None and path.is_file():
            self.shown.append(name)
            uri, width = _img(path)
            self.parts.append(f'<figure data-figure="{_e(name)}"><img alt="{_e(name)}" width="{width}" src="{uri}">'
                              f'<figcaption>{_e(FIGURE_CAPTIONS.get(name, name))} <code>{_e(fname)}</code>'
                              "</figcaption></figure>")
        else:
            why = self.skipped.get(name, "not produced by this run")
            self.parts.append(f'<p class="skip" data-skipped="{_e(name)}">{_e(name)}: {_e(why)}</p>')


def _read_json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.is_file() else {}


def render_report(run_dir: str | Path, summary: Mapping[str, Any] | None = None, *,
                  title: str | None = None) -> str:
    """The report page of ``run_dir`` as a string (see the module docstring for what it reads)."""
    run_dir = Path(run_dir)
    if summary is None:
        summary = _read_json(run_dir / "summary.json")
    figs = run_dir / "figures"
    bank_figs, result_figs = _read_json(figs / "figures.json"), _read_json(figs / "results_figures.json")
    files = {**bank_figs.get("files", {}), **result_figs.get("files", {})}
    skipped = {**bank_figs.get("skipped", {}), **result_figs.get("skipped", {})}
    for name in list(skipped):
        if name in files:  # one of the two writers made it after all
            skipped.pop(name)
    page = _Page(figs, files, skipped)

    cfg = summary.get("config") or {}
    machine = summary.get("machine") or {}
    title = title or f"ECHO demo run: {run_dir.name}"
    meta = []
    if summary.get("date"):
        meta.append(f"run on {summary['date']}")
    if cfg.get("env"):
        meta.append(f"env {cfg['env']}")
    if summary.get("wall_s") is not None:
        meta.append(f"{summary['wall_s']:.0f} s wall clock")
    if machine.get("processor"):
        meta.append(f"{machine['processor']} ({machine.get('threads', '?')} torch threads)")

    # ---- results
    page.h2("results", "Results")
    rates = variant_rates(summary, "variants")
    if rates:
        page.add("<h3>Ablation: held-out goal variants of the source tasks</h3>")
        page.add(_rates_table(rates, summary.get("variants")))
        page.figure("variants")
        page.add(_per_task_table(summary, "variants"))
    cross = variant_rates(summary, "cross_task")
    if cross:
        page.add("<h3>Cross-task: unseen target tasks, memories from the source tasks only</h3>")
        page.add(_rates_table(cross, summary.get("cross_task")))
        page.figure("cross_task")
        page.add(_per_task_table(summary, "cross_task"))
    if not rates and not cross:
        page.add('<p class="skip">The summary holds no success rates.</p>')

    page.h2("memory-matters", "Memory matters")
    mm = memory_matters(summary)
    if mm is not None:
        tasks = ", ".join(mm.tasks)
        page.add(f'<p class="note">Protocol: {_e(mm.protocol)}{"; tasks: " + _e(tasks) if tasks else ""}.</p>')
        page.add(_rates_table(mm.arms))
        if mm.paired:
            page.add(_table(["comparison", "wins", "losses", "p-value"],
                            [[k.replace("_", " "), int(v.get("wins", 0)), int(v.get("losses", 0)),
                              f"{v['p_value']:.3g}" if "p_value" in v else ""] for k, v in mm.paired.items()],
                            num=(1, 2, 3)))
    page.figure("memory_matters")

    page.h2("lifelong", "Lifelong")
    curves = lifelong_curves(summary)
    if curves:
        n_trials = max(len(c.trial) for c in curves)
        rows = []
        for i in range(n_trials):
            row: list[Any] = [i + 1]
            for c in curves:
                row.append(f"{_pct(c.rate[i])} ({_pct(c.lo[i])} - {_pct(c.hi[i])})" if i < len(c.rate) else "")
            rows.append(row)
        page.add(_table(["trial", *[f"{c.arm} (n={c.episodes})" for c in curves]], rows,
                        num=range(0, len(curves) + 1)))
    page.figure("lifelong")

    page.h2("retrieval-precision", "Retrieval precision")
    rp = retrieval_precision(summary)
    if rp is not None:
        head = ["stage"] + [f"{m} {p}" for p in rp.phases for m in ("top-1", "top-k")] + ["lookups"]
        rows = []
        for i, st in enumerate(rp.stages):
            rows.append([st] + [_pct(v[p][i]) for p in rp.phases for v in (rp.top1, rp.topk)]
                        + [" / ".join(str(rp.n[p][i]) for p in rp.phases)])
        rows.append(["all stages"] + [_pct(v[p]) for p in rp.phases for v in (rp.overall_top1, rp.overall_topk)]
                    + [""])
        page.add(_table(head, rows, num=range(1, len(head))))
    page.figure("retrieval_precision")

    page.h2("alpha-sweep", "Injection strength alpha_0")
    curve = sweep_curve(summary)
    sweep_data = result_figs.get("data", {}).get("alpha_sweep")  # a sweep_alpha.json the figures read
    if curve is not None:
        rows = list(zip(curve.alpha, curve.rate, curve.lo, curve.hi, curve.episodes, strict=True))
    elif sweep_data:
        rows = list(zip(*(sweep_data[k] for k in ("alpha", "rate", "lo", "hi", "episodes")), strict=True))
    else:
        rows = []
    if rows:
        page.add(_table(["alpha_0", "success", "95% CI", "episodes"],
                        [[f"{a:g}", _pct(r), f"{_pct(lo)} - {_pct(hi)}", n] for a, r, lo, hi, n in rows],
                        num=(0, 1, 2, 3)))
    page.figure("alpha_sweep")

    # ---- memory
    page.h2("memory", "Memory tree")
    bd = bank_figs.get("data", {})
    if bd:
        page.add(f'<p class="note">{bd.get("n_memories")} memories, {bd.get("n_nodes")} nodes, '
                 f'depth {bd.get("max_depth")}.</p>')
    for name in ("icicle", "depth_stats", "poincare", "visits"):
        page.figure(name)
    ds = bd.get("depth_stats")
    if ds:
        page.add(_table(["depth", "nodes", "leaves", "mean subtree", "median", "max"],
                        zip(ds["depth"], ds["n_nodes"], ds["n_leaves"], [f"{v:.1f}" for v in ds["mean_subtree_size"]],
                            [f"{v:g}" for v in ds["median_subtree_size"]], ds["max_subtree_size"], strict=True),
                        num=range(6)))
    vs = bd.get("visits")
    if vs:
        head = ["depth", "nodes scored per query", "queries reaching it"]
        cols = [vs["depth"], [f"{v:.2f}" for v in vs["mean_per_query"]], [_pct(v) for v in vs["reach_fraction"]]]
        if vs.get("n_nodes") is not None:
            head += ["nodes in the tree", "queries scoring all of them"]
            cols += [vs["n_nodes"], [_pct(v) for v in vs["all_fraction"]]]
        page.add(_table(head, zip(*cols, strict=True), num=range(len(head))))

    # ---- trace table
    page.h2("trace", "Retrieval trace (App. D.3)")
    trace_csv = figs / "retrieval_trace.csv"
    if trace_csv.is_file():
        note = (bd.get("trace_table") or {}).get("note")
        if note:
            page.add(f'<p class="note">{_e(note)}</p>')
        with trace_csv.open() as fh:
            rec = list(csv.DictReader(fh))
        k = sum(1 for c in (rec[0] if rec else {}) if c.endswith("_id"))
        rows = []
        for r in rec:
            row = [r["row"], r["step"], r["keyframe"]]
            for j in range(1, k + 1):
                hit = r.get(f"top{j}_subgoal") or r.get(f"top{j}_instruction", "")
                row.append(f"{hit} (ID {r[f'top{j}_id']})" if r.get(f"top{j}_id") else "")
            row.append(" / ".join(f"{float(r[f'top{j}_score']):.2f}" for j in range(1, k + 1) if r.get(f"top{j}_score")))
            rows.append(row)
        page.add(_table(["", "t", "semantic keyframe", *[f"top-{j}" for j in range(1, k + 1)], "similarity"], rows,
                        num=(0, 1), wrap=range(3, 3 + k), cls="trace"))
    else:
        page.add(f'<p class="skip">{_e(skipped.get("trace_table", "no retrieval trace in this run"))}</p>')

    # ---- latency, stages
    page.h2("latency", "Retrieval latency")
    page.figure("latency")
    stages = summary.get("stages") or {}
    if stages:
        page.h2("stages", "Stages")
        page.add(_table(["stage", "seconds", "cached"],
                        [[k, f"{v.get('seconds', 0):.1f}", "yes" if v.get("cached") else "no"] for k, v in stages.items()],
                        num=(1,)))
    nav = " ".join(f'<a href="#{_e(a)}">{_e(t)}</a>' for a, t in page.toc)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<meta name=\"generator\" content=\"echo-vla report\"><title>{_e(title)}</title>"
            f"<style>{CSS}</style></head><body>"
            f"<h1>{_e(title)}</h1><p class=\"meta\">{_e(' · '.join(meta))}</p><nav>{nav}</nav>"
            + "".join(page.parts) + "</body></html>\n")


def write_report(run_dir: str | Path, *, summary: Mapping[str, Any] | None = None, out: str | Path | None = None,
                 title: str | None = None) -> Path:
    """Write the report of ``run_dir`` to ``out`` (default ``run_dir/report.html``); returns its path."""
    run_dir = Path(run_dir)
    out = run_dir / "report.html" if out is None else Path(out)
    out.write_text(render_report(run_dir, summary, title=title), encoding="utf-8")
    return out
