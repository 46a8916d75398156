"""A small real memory tree with readable texts, for the viz tests and docs/viz.md.

Vectors come from ``echo_vla.memory.synthetic`` (suite -> task -> sub-goal hierarchy on L^n); each
memory gets the instruction of its task, the sub-goal text of its sub-goal and its suite as source, and
all of them go into a real ``ConeTree``. Run ``python -m echo_vla.viz.demo OUT.json`` to save it as a
tree-snapshot JSON that every ``echo-vla viz`` verb accepts.

``python -m echo_vla.viz.demo DIR`` writes ``DIR/tree.json`` and ``DIR/run/traces.jsonl``: real cone-tree
searches of held-out queries, in the format eval runs write (docs/viz.md).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SUITES", "demo_tree", "demo_queries", "demo_traces", "demo_snapshot", "write_demo"]

SUITES = ("libero_spatial", "libero_object", "libero_goal")
_OBJECTS = ("black bowl", "white mug", "wine bottle", "cream cheese", "ketchup", "alphabet soup")
_TARGETS = ("plate", "stove", "cabinet", "basket", "rack", "tray")
_SUBGOALS = ("approach the {o}", "grasp the {o}", "move the {o} toward the {t}", "place the {o} on the {t}")


def _texts(path: np.ndarray) -> tuple[list[str], list[str], list[str]]:
    ins, sg, src = [], [], []
    for s, t, g in path[:, :3].tolist():
        o, tg = _OBJECTS[(s * 2 + t) % len(_OBJECTS)], _TARGETS[(s + 3 * t) % len(_TARGETS)]
        ins.append(f"put the {o} on the {tg}" + ("" if s == 0 else f" ({SUITES[s].split('_')[1]} layout {t})"))
        sg.append(_SUBGOALS[g % len(_SUBGOALS)].format(o=o, t=tg))
        src.append(SUITES[s % len(SUITES)])
    return ins, sg, src


def demo_tree(n: int = 300, *, dim: int = 17, seed: int = 0, leaf_capacity: int = 16) -> Any:
    """A ``ConeTree`` over ``n`` memories of 3 suites x 4 tasks x 4 sub-goals (``dim`` = n+1 coordinates)."""
    from echo_vla.memory import ConeTree, ConeTreeConfig, EntryTable
    from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

    cfg = SyntheticConfig(dim=dim, branching=(3, 4, 4), spread=(1.0, 0.5, 0.3))
    z, path = synthetic_memories(n, cfg, seed=seed)
    ins, sg, src = _texts(path)
    table = EntryTable.from_arrays(z, instruction=ins, subgoal=sg, source=src)
    tree_cfg = ConeTreeConfig(leaf_capacity=leaf_capacity, min_split_size=min(8, leaf_capacity), seed=seed)
    return ConeTree.build(table, tree_cfg)


def demo_queries(n: int, *, dim: int = 17, seed: int = 1) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """Held-out query vectors from the same hierarchy: ``z``, their (suite, task, sub-goal, ...) paths, and
    their instruction and sub-goal texts."""
    from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

    cfg = SyntheticConfig(dim=dim, branching=(3, 4, 4), spread=(1.0, 0.5, 0.3))
    z, path = synthetic_memories(n, cfg, seed=seed)
    ins, sg, _ = _texts(path)
    return z, path, ins, sg


def demo_snapshot(n: int = 300, *, seed: int = 0):
    """:func:`demo_tree` as a :class:`~echo_vla.viz.tree.TreeSnapshot`."""
    from .adapter import snapshot_from_tree

    return snapshot_from_tree(demo_tree(n, seed=seed))


def demo_traces(tree: Any, n_queries: int = 24, *, steps_per_episode: int = 8, k: int = 5, seed: int = 1,
                with_raw: bool = False) -> list[dict[str, Any]]:
    """``traces.jsonl`` records of real beam searches (beam width 3) over ``tree``: one per query, grouped
    into episodes of ``steps_per_episode`` steps, each on one task, whose sub-goal changes every second step.
    ``with_raw`` keeps the retriever's own trace under ``"_raw"`` (tests compare against it)."""
    import torch

    from echo_vla.memory import ConeTreeRetriever

    from .adapter import visited_from_search_trace

    # Each episode runs one task through its sub-goals (one sub-goal per two steps), like a rollout would.
    z, path, ins, sg = demo_queries(max(2000, 40 * n_queries), dim=tree.dim, seed=seed)
    rng = np.random.default_rng(seed)
    tasks = [tuple(t) for t in np.unique(path[:, :2], axis=0).tolist()]
    pick: list[int] = []
    used: set[int] = set()
    for i in range(n_queries):
        if i % steps_per_episode == 0:
            task = tasks[int(rng.integers(len(tasks)))]
        goal = (i % steps_per_episode) // 2 % 4
        match = np.flatnonzero((path[:, 0] == task[0]) & (path[:, 1] == task[1]) & (path[:, 2] == goal))
        free = [int(j) for j in match if int(j) not in used]
        j = free[0] if free else int(match[0])
        used.add(j)
        pick.append(j)
    ret = ConeTreeRetriever(tree, beam_width=3, count_hits=False)
    out = []
    for i, j in enumerate(pick):
        res = ret.search(torch.from_numpy(z[j]), k=k)
        rec: dict[str, Any] = {
            "episode": f"ep{i // steps_per_episode}",
            "step": i % steps_per_episode,
            "instruction": ins[j],
            "subgoal": sg[j],
            "topk": [
                {"id": e.id, "instruction": e.instruction, "subgoal": e.subgoal, "score": float(s)}
                for e, s in zip(res.entries[0], res.scores[0], strict=True)
            ],
            "visited": visited_from_search_trace(res.trace[0]),
        }
        if with_raw:
            rec["_raw"] = res.trace[0]
        out.append(rec)
    return out


def write_demo(out: str | Path, n: int = 300, *, seed: int = 0, n_queries: int = 24) -> tuple[Path, Path]:
    """Write ``out/tree.json`` (a tree snapshot) and ``out/run/traces.jsonl``; returns both paths."""
    out = Path(out)
    (out / "run").mkdir(parents=True, exist_ok=True)
    tree = demo_tree(n, seed=seed)
    from .adapter import snapshot_from_tree

    bank = snapshot_from_tree(tree).save_json(out / "tree.json")
    traces = out / "run" / "traces.jsonl"
    with traces.open("w") as fh:
        for rec in demo_traces(tree, n_queries, seed=seed + 1):
            fh.write(json.dumps(rec) + "\n")
    return bank, traces


if __name__ == "__main__":  # python -m echo_vla.viz.demo DIR [N]
    if len(sys.argv) < 2:
        sys.exit("usage: python -m echo_vla.viz.demo DIR [N]")
    bank_path, traces_path = write_demo(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 300)
    print(f"{bank_path}: {json.loads(bank_path.read_text())['entries']['ids'].__len__()} memories")
    print(f"{traces_path}: {sum(1 for _ in traces_path.open())} search traces")
