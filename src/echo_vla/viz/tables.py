"""The retrieval-trace table of App. D.3: per semantic keyframe, the top-k memories with id and similarity."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["TraceRow", "trace_table", "trace_table_markdown", "trace_table_csv", "default_episode", "keyframe_rule",
           "memory_text"]


@dataclass
class TraceRow:
    episode: str
    step: int
    keyframe: str
    query: str
    hits: list[dict[str, Any]]  # up to k of {"id", "instruction", "subgoal", "score"}, best first


def _keyframe_records(traces: Sequence[Mapping[str, Any]]) -> list[tuple[Mapping[str, Any], str]]:
    """Which steps are semantic keyframes, in order of preference: those a run marks with ``keyframe``;
    else the first step of every run of the same ``subgoal`` (the sub-goal being executed) within an
    episode; else, for runs that record neither, the steps where the top-1 retrieved memory's sub-goal
    changes (the retrieval moved to another branch). Steps without hits are never keyframes."""
    ordered = sorted(traces, key=lambda t: (str(t["episode"]), int(t["step"])))
    if any("keyframe" in t for t in ordered):
        out = []
        for t in ordered:
            kf = t.get("keyframe")
            if kf:
                out.append((t, kf if isinstance(kf, str) else str(t.get("subgoal", ""))))
        return out
    field = "subgoal" if any("subgoal" in t for t in ordered) else None
    out, prev = [], None
    for t in ordered:
        if not t["topk"] and field is None:
            continue
        if field is not None:
            label = str(t.get(field) or "")
        else:
            label = str(max(t["topk"], key=lambda h: float(h["score"])).get("subgoal", ""))
        key = (str(t["episode"]), label)
        if key != prev:
            out.append((t, label))
        prev = key
    return out


def default_episode(traces: Sequence[Mapping[str, Any]]) -> str | None:
    """The episode App. D.3 would show: a trace over an episode's stages, so the successful episode (its
    records say ``success``) with the most keyframes, the first in file order among equals; where none
    succeeded, the same over all episodes. None for no traces."""
    if not traces:
        return None
    order: dict[str, int] = {}
    for t in traces:
        order.setdefault(str(t["episode"]), len(order))
    rows: dict[str, int] = dict.fromkeys(order, 0)
    for t, _ in _keyframe_records(traces):
        rows[str(t["episode"])] += 1
    won = {str(t["episode"]) for t in traces if t.get("success") is True}
    pool = [e for e in order if e in won] or list(order)
    return max(pool, key=lambda e: (rows[e], -order[e]))


def trace_table(traces: Sequence[Mapping[str, Any]], *, k: int = 3, episode: str | None = None) -> list[TraceRow]:
    """Rows of the trace table, ordered by episode then step; ``episode`` keeps one episode only."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if episode is not None:
        traces = [t for t in traces if str(t["episode"]) == str(episode)]
        if not traces:
            raise ValueError(f"no trace records for episode {episode!r}")
    rows = []
    for t, kf in _keyframe_records(traces):
        hits = sorted(t["topk"], key=lambda h: -float(h["score"]))[:k]
        rows.append(
            TraceRow(
                episode=str(t["episode"]),
                step=int(t["step"]),
                keyframe=kf,
                query=str(t.get("instruction", "")),
                hits=[
                    {
                        "id": str(h["id"]),
                        "instruction": str(h.get("instruction", "")),
                        "subgoal": str(h.get("subgoal", "")),
                        "score": float(h["score"]),
                    }
                    for h in hits
                ],
            )
        )
    return rows


def keyframe_rule(traces: Sequence[Mapping[str, Any]]) -> str:
    """How :func:`trace_table` picks its rows for these traces, in words (the note under the table)."""
    if any("keyframe" in t for t in traces):
        return "Keyframes: the steps the run marks as keyframes."
    if any("subgoal" in t for t in traces):
        return "Keyframes: the first step of every stretch with the same sub-goal being executed."
    return ("Keyframes: the steps where the top-1 retrieved memory's sub-goal changes (the run records no "
            "executed sub-goal), so the keyframe column is that memory's sub-goal.")


def memory_text(hit: Mapping[str, Any]) -> str:
    """A retrieved memory in one phrase: its sub-goal where that already names the task (``"<task>: ..."``),
    else instruction / sub-goal, else whichever it has."""
    ins, sg = str(hit.get("instruction", "")), str(hit.get("subgoal", ""))
    if sg and (not ins or sg.startswith(ins)):
        return sg
    return f"{ins} / {sg}" if ins and sg else ins


def _md(text: str) -> str:
    return text.replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def trace_table_markdown(rows: Sequence[TraceRow], *, k: int = 3) -> str:
    """App. D.3 layout: Step | Episode | Semantic keyframe | Top-1 .. Top-k (instruction, ID) | Similarity."""
    head = ["Step", "Episode", "t", "Semantic keyframe"] + [f"Top-{j + 1} retrieved memory" for j in range(k)]
    head.append("Similarity")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, r in enumerate(rows):
        cells = [f"S{i + 1}", _md(r.episode), str(r.step), _md(r.keyframe)]
        for j in range(k):
            if j < len(r.hits):
                h = r.hits[j]
                cells.append(f"{_md(memory_text(h))} <br> ID: {_md(h['id'])}")
            else:
                cells.append("")
        cells.append(" / ".join(f"{h['score']:.2f}" for h in r.hits))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def trace_table_csv(rows: Sequence[TraceRow], *, k: int = 3) -> str:
    """One CSV line per keyframe with full-precision scores."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    head = ["row", "episode", "step", "keyframe", "query_instruction"]
    for j in range(1, k + 1):
        head += [f"top{j}_id", f"top{j}_instruction", f"top{j}_subgoal", f"top{j}_score"]
    w.writerow(head)
    for i, r in enumerate(rows):
        line: list[Any] = [f"S{i + 1}", r.episode, r.step, r.keyframe, r.query]
        for j in range(k):
            if j < len(r.hits):
                h = r.hits[j]
                line += [h["id"], h["instruction"], h["subgoal"], repr(h["score"])]
            else:
                line += ["", "", "", ""]
        w.writerow(line)
    return buf.getvalue()
