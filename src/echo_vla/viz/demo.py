"""A small real memory tree with readable texts, for the viz tests and docs/viz.md.

Vectors come from ``echo_vla.memory.synthetic`` (suite -> task -> sub-goal hierarchy on L^n); each
memory gets the instruction of its task, the sub-goal text of its sub-goal and its suite as source, and
all of them go into a real ``ConeTree``. Run ``python -m echo_vla.viz.demo OUT.json`` to save it as a
tree-snapshot JSON that every ``echo-vla viz`` verb accepts.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

__all__ = ["SUITES", "demo_tree", "demo_snapshot"]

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


def demo_queries(n: int, *, dim: int = 17, seed: int = 1) -> tuple[np.ndarray, list[str], list[str]]:
    """Held-out query vectors from the same hierarchy, with their instruction and sub-goal texts."""
    from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

    cfg = SyntheticConfig(dim=dim, branching=(3, 4, 4), spread=(1.0, 0.5, 0.3))
    z, path = synthetic_memories(n, cfg, seed=seed)
    ins, sg, _ = _texts(path)
    return z, ins, sg


def demo_snapshot(n: int = 300, *, seed: int = 0):
    """:func:`demo_tree` as a :class:`~echo_vla.viz.tree.TreeSnapshot`."""
    from .adapter import snapshot_from_tree

    return snapshot_from_tree(demo_tree(n, seed=seed))


if __name__ == "__main__":  # python -m echo_vla.viz.demo OUT.json [N]
    if len(sys.argv) < 2:
        sys.exit("usage: python -m echo_vla.viz.demo OUT.json [N]")
    snap = demo_snapshot(int(sys.argv[2]) if len(sys.argv) > 2 else 300)
    snap.save_json(sys.argv[1])
    print(f"{sys.argv[1]}: {snap.n_memories} memories, {len(snap)} nodes, depth {snap.max_depth}")
