"""``echo-vla explore``: one self-contained HTML page (CSS, JS and data inlined; nothing fetched) to browse
a memory tree: zoomable icicle, node details with their entries, instruction search."""

from __future__ import annotations

import html
import json
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .stats import icicle_layout
from .tree import TreeSnapshot

__all__ = ["explorer_payload", "render_explorer", "write_explorer"]


def _codes(values: list[str]) -> tuple[list[str], np.ndarray]:
    vocab: dict[str, int] = {}
    codes = np.fromiter((vocab.setdefault(v, len(vocab)) for v in values), dtype=np.int64, count=len(values))
    return list(vocab), codes


def explorer_payload(
    tree: TreeSnapshot,
    *,
    title: str = "ECHO memory tree",
    max_entries_per_node: int = 500,
    max_entries_total: int = 50_000,
    max_nodes_per_instruction: int = 50,
    visits: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """The page's data: nodes in preorder with icicle positions, entries as columns over string tables,
    and for every distinct instruction the nodes that hold it (what the search box reads).

    Leaves list at most ``max_entries_per_node`` of their entries, and fewer where the page would otherwise
    list more than ``max_entries_total`` (an equal share per entry-holding node; ``truncated`` marks a
    cut), so a million-memory bank still gives a page a browser opens. Sizes and the search index always
    count every entry.
    """
    if max_entries_per_node < 1 or max_entries_total < 1:
        raise ValueError("max_entries_per_node and max_entries_total must be >= 1")
    holders = sum(1 for n in tree.nodes.values() if n.entries)
    per_node = max(1, min(max_entries_per_node, max_entries_total // max(1, holders)))
    e = tree.entries
    ins_vocab, ins = _codes(list(e.instruction))
    sg_vocab, sg = _codes(list(e.subgoal))
    src_vocab, src = _codes(list(e.source))
    cells = {c.node_id: c for c in icicle_layout(tree)}
    order = tree.preorder
    index = {nid: i for i, nid in enumerate(order)}
    kept_rows: list[int] = []
    nodes = []
    ins_nodes: dict[int, dict[int, int]] = {}
    # Sub-goal tallies bottom-up with numpy bincounts (one pass, not one subtree scan per node); a child's
    # tally is dropped once its parent has summed it, so at most one tally per open path stays in memory.
    tallies: dict[str, np.ndarray] = {}
    top_of: dict[str, list] = {}
    n_sg = len(sg_vocab)
    for nid in reversed(order):
        node = tree.nodes[nid]
        rows = np.asarray(node.entries, dtype=np.int64)
        t = np.bincount(sg[rows], weights=e.count[rows], minlength=n_sg) if rows.size else np.zeros(n_sg)
        for ch in node.children:
            t = t + tallies.pop(ch)
        tallies[nid] = t
        nz = np.flatnonzero(t)
        best = nz[np.argsort(-t[nz], kind="stable")][:4]
        top_of[nid] = [[sg_vocab[int(k)], int(t[k])] for k in best if sg_vocab[int(k)]][:3]
        for r in node.entries:
            held = ins_nodes.setdefault(int(ins[r]), {})
            held[index[nid]] = held.get(index[nid], 0) + int(e.count[r])
    for nid in order:
        node = tree.nodes[nid]
        shown = node.entries[:per_node]
        local = []
        for r in shown:
            local.append(len(kept_rows))
            kept_rows.append(r)
        nodes.append(
            {
                "id": nid,
                "p": -1 if node.parent is None else index[node.parent],
                "d": node.depth,
                "size": node.size,
                "w": node.weight,
                "x": cells[nid].x0,
                "label": node.label,
                "top": top_of[nid],
                "ch": [index[c] for c in node.children],
                "e": local,
                "truncated": len(node.entries) > len(shown),
            }
        )
    kr = np.asarray(kept_rows, dtype=np.int64)
    payload: dict[str, Any] = {
        "title": title,
        "n_memories": tree.n_memories,
        "max_depth": tree.max_depth,
        "sources": [s for s in src_vocab if s],
        "strings": {"instruction": ins_vocab, "subgoal": sg_vocab, "source": src_vocab},
        "nodes": nodes,
        "entries": {
            "id": [e.ids[int(r)] for r in kr],
            "ins": ins[kr].tolist(),
            "sg": sg[kr].tolist(),
            "src": src[kr].tolist(),
            "cnt": e.count[kr].tolist(),
        },
        "ins_nodes": [
            sorted(ins_nodes.get(code, {}).items(), key=lambda kv: -kv[1])[:max_nodes_per_instruction]
            for code in range(len(ins_vocab))
        ],
    }
    if visits is not None:
        payload["visits"] = {str(k): int(v) for k, v in visits.items()}
    return payload


def _asset(name: str) -> str:
    return resources.files("echo_vla.viz").joinpath(name).read_text(encoding="utf-8")


def render_explorer(payload: Mapping[str, Any]) -> str:
    """The HTML page for ``payload``. The JSON is escaped so that no text in the bank can close the
    script element or inject markup."""
    data = json.dumps(payload, ensure_ascii=True, separators=(",", ":"))
    data = data.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
    page = _asset("explorer.html")
    page = page.replace("__TITLE__", html.escape(str(payload.get("title", "ECHO memory tree"))))
    page = page.replace("/*__CSS__*/", _asset("explorer.css"))
    head, sep, tail = page.partition("/*__JS__*/")
    page = head + _asset("explorer.js") + tail if sep else page
    head, sep, tail = page.partition("__DATA__")  # last, so that nothing in the data is substituted again
    if not sep:
        raise RuntimeError("explorer template has no __DATA__ slot")
    return head + data + tail


def write_explorer(tree: TreeSnapshot, out: str | Path, **kwargs: Any) -> Path:
    """Write the explorer page for ``tree`` to ``out``; keyword arguments go to :func:`explorer_payload`."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_explorer(explorer_payload(tree, **kwargs)), encoding="utf-8")
    return out
