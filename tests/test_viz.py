"""Figures from a small real bank: each renders, and the data behind it is checked against the tree."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli_text import words
from echo_vla.geometry import dist, expmap, expmap0, lorentz_centroid, lorentz_norm, project_tangent
from echo_vla.viz import (
    EntryColumns,
    NodeView,
    TreeSnapshot,
    depth_statistics,
    explorer_payload,
    fit_poincare_projection,
    icicle_layout,
    latency_curves,
    lorentz_to_poincare,
    node_visit_counts,
    render_explorer,
    snapshot_from_tree,
    trace_table,
    trace_table_csv,
    trace_table_markdown,
    visited_from_search_trace,
    visits_per_depth,
)
from echo_vla.viz.demo import demo_traces, demo_tree, write_demo
from echo_vla.viz.runs import load_traces, parse_latency, parse_sweep
from echo_vla.viz.tables import default_episode

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def tree():
    return demo_tree(300, seed=0)


@pytest.fixture(scope="module")
def snap(tree):
    return snapshot_from_tree(tree)


@pytest.fixture(scope="module")
def traces(tree):
    """A run's traces.jsonl records from real cone-tree searches: 3 episodes x 8 steps."""
    return demo_traces(tree, 24, seed=1, with_raw=True)


def _write_run(run: Path, traces) -> None:
    run.mkdir(parents=True, exist_ok=True)
    with (run / "traces.jsonl").open("w") as fh:
        for t in traces:
            fh.write(json.dumps({k: v for k, v in t.items() if k != "_raw"}) + "\n")
    sweep = [{"alpha_0": a, "success_rate": s, "std": 0.05, "episodes": 20}
             for a, s in [(0.0, 0.5), (0.01, 0.6), (0.03, 0.7), (0.1, 0.55), (0.3, 0.3)]]
    (run / "sweep_alpha.json").write_text(json.dumps(sweep))


# ---------------------------------------------------------------------------------------------- snapshot
def test_snapshot_matches_the_cone_tree(tree, snap):
    assert len(snap) == tree.num_nodes and snap.n_memories == len(tree) == 300
    for i in range(tree.num_nodes):
        info, node = tree.node(i), snap.nodes[str(i)]
        assert (node.depth, node.size, node.weight, node.label) == (info.depth, info.size, info.weight, info.label)
        assert [int(c) for c in node.children] == list(info.children)
    assert snap.max_depth == tree.max_depth >= 2  # a real hierarchy, not a flat list


def test_snapshot_json_round_trip(snap, tmp_path):
    back = TreeSnapshot.load_json(snap.save_json(tmp_path / "tree.json"))
    assert back.preorder == snap.preorder
    assert [back.nodes[n].size for n in back.preorder] == [snap.nodes[n].size for n in snap.preorder]
    np.testing.assert_allclose(back.entries.z, snap.entries.z)
    np.testing.assert_allclose(back.nodes["3"].centroid, snap.nodes["3"].centroid)


def _entries(n):
    return EntryColumns(ids=[f"e{i}" for i in range(n)], instruction=["a"] * n, subgoal=["s"] * n,
                        source=["x"] * n, count=np.ones(n, np.int64))


@pytest.mark.parametrize(
    "nodes, message",
    [
        ([NodeView("a", None), NodeView("b", None)], "exactly one root"),
        ([NodeView("a", None), NodeView("b", "zz")], "unknown parent"),
        ([NodeView("a", None), NodeView("b", "c"), NodeView("c", "b")], "not reachable"),
        ([NodeView("a", None, entries=[0]), NodeView("b", "a", entries=[0])], "held by both"),
        ([NodeView("a", None, entries=[7])], "there are 2 entries"),
        ([NodeView("a", None), NodeView("a", "a")], "appears twice"),
    ],
)
def test_snapshot_rejects_malformed_trees(nodes, message):
    with pytest.raises(ValueError, match=message):
        TreeSnapshot(nodes, _entries(2))


# ---------------------------------------------------------------------------------------------- icicle
def test_icicle_widths_sum_to_the_memory_count_at_every_depth(snap):
    cells = icicle_layout(snap)
    n = snap.n_memories
    assert len(cells) == len(snap)
    for d in range(snap.max_depth + 1):
        band = sum(c.width for c in cells if c.depth == d)
        ended = sum(c.width for c in cells if c.depth < d and c.is_leaf)
        assert band + ended == n, d
    by_id = {c.node_id: c for c in cells}
    for c in cells:  # children tile their parent exactly, left to right
        kids = [by_id[k] for k in snap.nodes[c.node_id].children]
        if kids:
            assert kids[0].x0 == c.x0
            assert sum(k.width for k in kids) == c.width
            for a, b in zip(kids, kids[1:], strict=False):
                assert b.x0 == a.x0 + a.width
    weighted = icicle_layout(snap, weighted=True)
    assert [c.width for c in weighted if c.depth == 0] == [float(snap.entries.count.sum())]


def test_icicle_truncation_and_labels(snap, tree):
    cells = icicle_layout(snap, max_depth=1)
    assert max(c.depth for c in cells) == 1
    assert sum(c.width for c in cells if c.depth == 1) == snap.n_memories
    for c in cells:
        assert c.truncated == (c.depth == 1 and bool(snap.nodes[c.node_id].children))
        assert c.label == tree.labels[int(c.node_id)]  # the node's most frequent sub-goal
        assert c.label == tree.top_labels(int(c.node_id), 1)[0][0]


# ---------------------------------------------------------------------------------------------- depth statistics
def test_depth_statistics_match_the_tree(snap, tree):
    st = depth_statistics(snap)
    assert st.depth == list(range(tree.max_depth + 1))
    for d in st.depth:
        at = np.flatnonzero(tree.depth == d)
        sizes = tree.sub_hi[at] - tree.sub_lo[at]
        assert st.n_nodes[d] == at.size
        assert st.n_leaves[d] == int(tree.is_leaf[at].sum())
        assert st.mean_subtree_size[d] == pytest.approx(sizes.mean())
        assert st.max_subtree_size[d] == sizes.max()
    assert st.n_nodes[0] == 1 and st.mean_subtree_size[0] == 300
    # consolidation refines broad clusters: the mean subtree size shrinks with depth
    assert all(a > b for a, b in zip(st.mean_subtree_size, st.mean_subtree_size[1:], strict=False))


# ---------------------------------------------------------------------------------------------- visits
def test_visit_counts_match_the_search_traces(snap, traces):
    vs = visits_per_depth(traces)
    assert vs.n_queries == 24
    assert vs.visits[0] == 24  # every search starts at the root
    for d in range(1, len(vs.depth)):
        expected = sum(len(lv["nodes"]) for t in traces for lv in t["_raw"]["depths"] if lv["depth"] == d)
        assert vs.visits[d] == expected > 0
        reached = sum(any(lv["depth"] == d for lv in t["_raw"]["depths"]) for t in traces)
        assert vs.reach_fraction[d] == pytest.approx(reached / 24)
    counts = node_visit_counts(traces, snap)
    assert sum(counts.values()) == sum(vs.visits)
    # a node's children are scored exactly when the node is in the beam
    for t in traces:
        beam = visited_from_search_trace(t["_raw"], beam_only=True)
        assert all(set(b) <= set(v) for b, v in zip(beam, t["visited"], strict=True))


def test_visits_from_another_tree_are_refused(snap, traces):
    bad = [dict(traces[0], visited=[["0"], ["999999"]])]
    with pytest.raises(ValueError, match="does not have"):
        node_visit_counts(bad, snap)
    deep = next(n for n in snap.preorder if snap.nodes[n].depth == 2)
    with pytest.raises(ValueError, match="sits at depth 2"):
        node_visit_counts([dict(traces[0], visited=[[deep]])], snap)
    with pytest.raises(ValueError, match="no 'visited'"):
        visits_per_depth([{"episode": 0}])


# ---------------------------------------------------------------------------------------------- Poincaré disk
def test_lorentz_to_poincare_closed_form():
    v = torch.randn(50, 6, dtype=torch.float64) * torch.linspace(0.01, 4.0, 50, dtype=torch.float64)[:, None]
    for c in (1.0, 0.5, 2.0):
        x = expmap0(v, c=c).numpy()
        p = lorentz_to_poincare(x, c=c)
        r = np.linalg.norm(v.numpy(), axis=1)
        # |p| = tanh(sqrt(c) r / 2) / sqrt(c): the ball of radius 1/sqrt(c), same direction as v
        np.testing.assert_allclose(np.linalg.norm(p, axis=1), np.tanh(math.sqrt(c) * r / 2) / math.sqrt(c), rtol=1e-9)
        np.testing.assert_allclose(p / np.linalg.norm(p, axis=1, keepdims=True),
                                   v.numpy() / r[:, None], atol=1e-9)
    with pytest.raises(ValueError, match="curvature"):
        lorentz_to_poincare(np.ones((2, 3)), c=0.0)


def test_projection_keeps_distances_from_the_centroid_in_its_plane():
    g = torch.Generator().manual_seed(0)
    mu = expmap0(torch.randn(1, 8, generator=g, dtype=torch.float64))[0]
    # points Exp_mu(u) with u in a fixed 2-D subspace of T_mu: the projection must be exact on them
    basis = project_tangent(mu.expand(2, -1), torch.randn(2, 9, generator=g, dtype=torch.float64))
    basis = basis / lorentz_norm(basis, keepdim=True)  # unit tangent vectors: distances of a few units
    coef = torch.randn(40, 2, generator=g, dtype=torch.float64) * 1.5
    coef -= coef.mean(0)  # centred, so that mu is their centroid in the tangent space
    z = expmap(mu.expand(40, -1), coef @ basis).numpy()
    proj = fit_poincare_projection(z)
    xy = proj.transform(z)
    centre = lorentz_centroid(torch.from_numpy(z)).numpy()
    assert np.linalg.norm(proj.transform(centre[None])) < 1e-9  # the centroid sits at the centre
    d_disk = 2 * np.arctanh(np.linalg.norm(xy, axis=1))  # distance to the disk's centre (c = 1)
    d_true = dist(torch.from_numpy(centre).expand(40, -1), torch.from_numpy(z)).numpy()
    np.testing.assert_allclose(d_disk, d_true, rtol=1e-6, atol=1e-8)
    assert proj.explained.sum() == pytest.approx(1.0)


def test_projection_contracts_in_general(snap):
    z = snap.entries.z
    proj = fit_poincare_projection(z)
    xy = proj.transform(z)
    assert (np.linalg.norm(xy, axis=1) < 1).all()
    d_disk = 2 * np.arctanh(np.linalg.norm(xy, axis=1))
    mu = torch.from_numpy(proj.mu)
    d_true = dist(mu.expand(len(z), -1), torch.from_numpy(z.astype(np.float64))).numpy()
    assert (d_disk <= d_true + 1e-5).all()
    assert 0 < proj.explained.sum() < 1


def test_disk_view_links_parents_and_children(snap):
    from echo_vla.viz.figures import poincare_view

    view = poincare_view(snap, max_points=120, seed=3)
    assert len(view.entry_rows) == 120 and len(set(view.entry_rows.tolist())) == 120
    pos = {n: view.node_xy[i] for i, n in enumerate(view.node_ids)}
    children = [n for n in view.node_ids if snap.nodes[n].parent is not None]
    assert len(view.edges) == len(children)
    for edge, nid in zip(view.edges, children, strict=True):  # each edge runs parent -> child
        np.testing.assert_allclose(edge[0], pos[snap.nodes[nid].parent], atol=1e-6)
        np.testing.assert_allclose(edge[-1], pos[nid], atol=1e-6)
    for j, r in enumerate(view.entry_rows):  # each memory links to its leaf
        np.testing.assert_allclose(view.entry_parent_xy[j], pos[snap.owner_of(int(r))])
    assert set(view.entry_source) == {"libero_spatial", "libero_object", "libero_goal"}


# ---------------------------------------------------------------------------------------------- sweep, latency
def test_sweep_parsing_and_the_chosen_star():
    from echo_vla.viz.figures import plot_alpha_sweep

    sw = parse_sweep({"points": [{"alpha_0": 0.1, "success_rate": 0.4, "std": 0.1, "episodes": 10},
                                 {"alpha_0": 0.03, "success_rate": 0.8, "std": 0.0, "episodes": 10}],
                      "chosen": 0.03})
    assert [p.alpha_0 for p in sw.points] == [0.03, 0.1]
    fig = plot_alpha_sweep(sw)
    star = [ln for ln in fig.axes[0].get_lines() if ln.get_marker() == "*"]
    assert len(star) == 1 and list(star[0].get_xdata()) == [0.03] and list(star[0].get_ydata()) == [0.8]
    for bad, msg in [([], "non-empty"), ([{"alpha_0": 0.1}], "success_rate"),
                     ([{"alpha_0": 0.1, "success_rate": 1.5}], r"\[0, 1\]"),
                     ([{"alpha_0": 0.1, "success_rate": 0.5}] * 2, "repeat")]:
        with pytest.raises(ValueError, match=msg):
            parse_sweep(bad)


def test_latency_curves_pick_the_fastest_setting_that_reaches_the_recall():
    rows = parse_latency([
        {"method": "cone_tree", "n": 1000, "param": "beam=1", "recall_at_10": 0.80, "p50_ms": 0.01, "p99_ms": 0.02},
        {"method": "cone_tree", "n": 1000, "param": "beam=3", "recall_at_10": 0.96, "p50_ms": 0.03, "p99_ms": 0.05},
        {"method": "cone_tree", "n": 1000, "param": "beam=8", "recall_at_10": 0.99, "p50_ms": 0.09, "p99_ms": 0.1},
        {"method": "hnsw_ip", "n": 1000, "param": {"ef": 64}, "recall_at_10": 0.02, "p50_ms": 0.2, "p99_ms": 0.3},
        {"method": "hnsw_ip", "n": 1000, "param": {"ef": 16}, "recall_at_10": 0.01, "p50_ms": 0.1, "p99_ms": 0.2},
        {"method": "flat", "n": 10000, "param": "", "recall_at_10": 1.0, "p50_ms": 1.5, "p99_ms": 2.0},
        {"method": "flat", "n": 1000, "param": "", "recall_at_10": 1.0, "p50_ms": 0.15, "p99_ms": 0.2},
    ])
    curves = latency_curves(rows, min_recall=0.95)
    assert [r.param for r in curves["cone_tree"]] == ["beam=3"]
    assert [r.param for r in curves["hnsw_ip"]] == ['{"ef": 64}']  # none reaches it: the best recall
    assert [r.n for r in curves["flat"]] == [1000, 10000]
    with pytest.raises(ValueError, match="p50_ms"):
        parse_latency([{"method": "x", "n": 10, "recall_at_10": 1.0, "p99_ms": 1.0}])
    # the benchmark's bank save/open timing rows carry no recall: they are not search results
    timing = {"method": "bank_open", "n": 1000, "param": "", "recall_at_10": None, "p50_ms": 3.2, "p99_ms": None}
    assert parse_latency([timing, {"method": "flat", "n": 10, "recall_at_10": 1.0, "p50_ms": 1.0, "p99_ms": 2.0}]) \
        == parse_latency([{"method": "flat", "n": 10, "recall_at_10": 1.0, "p50_ms": 1.0, "p99_ms": 2.0}])
    with pytest.raises(ValueError, match="recall_at_10"):
        parse_latency([{"method": "x", "n": 10, "recall_at_10": "high", "p50_ms": 1.0, "p99_ms": 1.0}])


# ---------------------------------------------------------------------------------------------- trace table
def test_trace_table_rows_are_subgoal_keyframes_with_the_top3(traces):
    rows = trace_table(traces, k=3)
    # sub-goal changes every second step: 4 keyframes per episode of 8 steps
    assert len(rows) == 12 and [r.step for r in rows[:4]] == [0, 2, 4, 6]
    first = traces[0]
    assert [h["id"] for h in rows[0].hits] == [h["id"] for h in first["topk"][:3]]
    assert all(r.hits[0]["score"] >= r.hits[1]["score"] >= r.hits[2]["score"] for r in rows)
    md = trace_table_markdown(rows)
    assert md.count("\n") == 14 and f"ID: {first['topk'][0]['id']}" in md
    assert " / ".join(f"{h['score']:.2f}" for h in rows[0].hits) in md
    parsed = list(csv.DictReader(io.StringIO(trace_table_csv(rows))))
    assert len(parsed) == 12
    assert float(parsed[0]["top1_score"]) == first["topk"][0]["score"]
    assert parsed[0]["top2_instruction"] == first["topk"][1]["instruction"]
    marked = [dict(t, keyframe="grasp" if t["step"] == 5 else None) for t in traces]
    assert [(r.episode, r.step, r.keyframe) for r in trace_table(marked)] == [(f"ep{e}", 5, "grasp") for e in range(3)]
    with pytest.raises(ValueError, match="episode 'nope'"):
        trace_table(traces, episode="nope")


def test_trace_loader_names_bad_lines(tmp_path, traces):
    p = tmp_path / "traces.jsonl"
    good = json.dumps({k: v for k, v in traces[0].items() if k != "_raw"})
    p.write_text(good + "\n\n" + good + "\n")
    assert len(load_traces(tmp_path)) == 2
    p.write_text(good + "\n{oops\n")
    with pytest.raises(ValueError, match=r"traces.jsonl:2"):
        load_traces(p)
    p.write_text(json.dumps({"episode": 0, "step": 0, "topk": [{"id": "a"}], "visited": []}) + "\n")
    with pytest.raises(ValueError, match="'score'"):
        load_traces(p)


# ---------------------------------------------------------------------------------------------- explorer data
def test_explorer_payload_and_escaping(snap):
    payload = explorer_payload(snap, max_entries_per_node=4)
    nodes = payload["nodes"]
    assert [n["id"] for n in nodes] == snap.preorder
    for n in nodes:
        assert n["size"] == snap.nodes[n["id"]].size
        assert len(n["e"]) == min(4, len(snap.nodes[n["id"]].entries))
        assert n["truncated"] == (len(snap.nodes[n["id"]].entries) > 4)
    # every instruction is searchable, with all its memories counted even where listing was capped
    ins = payload["strings"]["instruction"]
    for code, where in enumerate(payload["ins_nodes"]):
        total = sum(int(c) for t, c in zip(snap.entries.instruction, snap.entries.count, strict=True) if t == ins[code])
        assert sum(cnt for _, cnt in where) == total
        assert all(nodes[i]["e"] or snap.nodes[nodes[i]["id"]].entries for i, _ in where)
    capped = explorer_payload(snap, max_entries_total=40)
    holders = [n for n in capped["nodes"] if snap.nodes[n["id"]].entries]
    per = max(1, 40 // len(holders))
    assert all(len(n["e"]) == min(per, len(snap.nodes[n["id"]].entries)) for n in holders)
    assert len(capped["entries"]["id"]) <= max(40, len(holders))
    evil = TreeSnapshot([NodeView("r", None, entries=[0])], EntryColumns(
        ids=["x"], instruction=["</script><img src=x onerror=alert(1)>"], subgoal=["s & t"], source=[""],
        count=np.ones(1, np.int64)))
    page = render_explorer(explorer_payload(evil, title="<b>t</b>"))
    assert "</script><img" not in page and "<title>&lt;b&gt;t&lt;/b&gt;</title>" in page
    assert page.count("</script>") == 2  # the data element and the code element, nothing injected
    assert "http://" not in page.replace("http://www.w3.org/2000/svg", "") and "https://" not in page


# ---------------------------------------------------------------------------------------------- end to end
def test_render_figures_from_a_bank_and_a_run(snap, traces, tmp_path):
    from echo_vla.viz.report import render_figures

    run = tmp_path / "run"
    _write_run(run, traces)
    lat = tmp_path / "retrieval.json"
    lat.write_text(json.dumps([{"method": m, "n": n, "param": "", "recall_at_10": 1.0, "p50_ms": n * f,
                                "p99_ms": 2 * n * f} for m, f in [("flat", 1e-4), ("cone_tree", 1e-6)]
                               for n in (1000, 10000)]))
    out = tmp_path / "figs"
    summary = render_figures(snap, out, run=run, latency=lat, max_depth=2, max_points=200)
    assert summary["skipped"] == {}
    for name in ("icicle", "depth_stats", "poincare", "visits", "alpha_sweep", "latency"):
        data = (out / summary["files"][name]).read_bytes()
        assert data[:8] == PNG and len(data) > 5000, name
    saved = json.loads((out / "figures.json").read_text())
    assert saved["data"]["visits"]["visits"] == visits_per_depth(traces).visits
    assert saved["data"]["depth_stats"] == depth_statistics(snap).as_dict()
    assert saved["data"]["alpha_sweep"]["points"][2] == {"alpha_0": 0.03, "success_rate": 0.7, "std": 0.05,
                                                         "episodes": 20}
    md = (out / "retrieval_trace.md").read_text()
    assert md.startswith("Retrieval trace of episode ep") and "\n\n| Step |" in md
    bare = render_figures(snap, tmp_path / "bare")
    assert set(bare["skipped"]) == {"visits", "trace_table", "alpha_sweep", "latency"}
    assert set(bare["files"]) == {"icicle", "depth_stats", "poincare"}


def test_cli_verbs(snap, traces, tmp_path):
    from echo_vla.cli import app

    bank = snap.save_json(tmp_path / "tree.json")
    run = tmp_path / "run"
    _write_run(run, traces)
    runner = CliRunner()
    res = runner.invoke(app, ["viz", str(bank), "--run", str(run), "--out", str(tmp_path / "f"),
                              "--latency", str(tmp_path / "none.json")])
    assert res.exit_code == 0, res.output
    assert "bank: 300 memories" in res.output and "latency         skipped" in res.output
    assert (tmp_path / "f" / "visits.png").is_file() and (tmp_path / "f" / "retrieval_trace.csv").is_file()
    res = runner.invoke(app, ["explore", str(bank), "--run", str(run), "--out", str(tmp_path / "x.html")])
    assert res.exit_code == 0, res.output
    page = (tmp_path / "x.html").read_text()
    data = json.loads(page.split('id="echo-data">', 1)[1].split("</script>", 1)[0])
    assert sum(data["visits"].values()) == sum(visits_per_depth(traces).visits)
    res = runner.invoke(app, ["sweep-alpha", "--from-json", str(run / "sweep_alpha.json"), "--out", str(tmp_path / "s")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "s" / "sweep_alpha.json").read_text())["chosen"] == 0.03
    assert (tmp_path / "s" / "alpha_sweep.png").read_bytes()[:8] == PNG
    res = runner.invoke(app, ["viz", str(tmp_path / "missing"), "--out", str(tmp_path / "g")])
    assert res.exit_code == 2 and "no memory bank" in words(res.output)


def test_load_bank_reads_a_real_memory_bank(tree, tmp_path):
    from echo_vla.memory import ConeTreeConfig
    from echo_vla.memory.store import MemoryBank
    from echo_vla.viz import load_bank

    entries = tree.table.entries()
    for i, e in enumerate(entries):
        e.episode_id = f"ep{i % 3}"
    cfg = ConeTreeConfig(leaf_capacity=16, min_split_size=8)
    with MemoryBank(tmp_path / "bank", dim=tree.dim, config=cfg) as bank:
        bank.append_many(entries)
        bank.commit("ep0")
        bank.commit("ep1")
        bank.discard("ep2")  # never reaches the tree, so never reaches a figure
        bank.consolidate()
        expected = bank.tree.stats()
    snap = load_bank(tmp_path / "bank")
    kept = {e.id for e in entries if e.episode_id != "ep2"}
    assert snap.n_memories == expected["entries"] and int(snap.entries.count.sum()) == len(kept)
    assert set(snap.entries.ids) <= kept
    assert len(snap) == expected["nodes"] and snap.max_depth == expected["depth"]
    assert load_bank(tmp_path / "bank").n_memories == snap.n_memories  # the bank was closed again
    with pytest.raises(ValueError, match="no memory bank"):
        load_bank(tmp_path / "nothing-here")


def test_demo_writes_a_bank_and_a_run(tmp_path):
    from echo_vla.viz import load_bank

    bank, traces_path = write_demo(tmp_path, 120, n_queries=6)
    snap = load_bank(bank)
    traces = load_traces(traces_path)
    assert snap.n_memories == 120 and len(traces) == 6
    assert sum(node_visit_counts(traces, snap).values()) == sum(visits_per_depth(traces).visits)


def test_trace_table_without_subgoals_uses_retrieval_keyframes_and_the_first_success(traces):
    bare = [{k: v for k, v in t.items() if k not in ("subgoal", "_raw")} for t in traces]
    for t in bare:
        t["success"] = t["episode"] == "ep1"
    assert default_episode(bare) == "ep1"
    rows = trace_table(bare, episode="ep1")
    ep1 = [t for t in bare if t["episode"] == "ep1"]
    top1 = [max(t["topk"], key=lambda h: h["score"])["subgoal"] for t in ep1]
    changes = [i for i in range(len(top1)) if i == 0 or top1[i] != top1[i - 1]]
    assert [r.step for r in rows] == [ep1[i]["step"] for i in changes]
    assert [r.keyframe for r in rows] == [top1[i] for i in changes]
    empty = [dict(t, topk=[]) for t in bare]
    assert trace_table(empty) == []


def test_figures_from_the_eval_trace_writer(tree, snap, tmp_path):
    """The eval package's traces.jsonl writer (echo_vla.eval.traces) feeds these loaders unchanged."""
    traces_mod = pytest.importorskip("echo_vla.eval.traces")
    from echo_vla.memory import ConeTreeRetriever
    from echo_vla.viz.demo import demo_queries
    from echo_vla.viz.report import render_figures

    z, _, ins, _ = demo_queries(6, seed=4)
    ret = ConeTreeRetriever(tree, count_hits=False)
    raw = []
    for i in range(6):
        res = ret.search(torch.from_numpy(z[i]), k=3)
        raw.append({"episode": f"e{i // 3}", "step": i % 3, "instruction": ins[i], "success": i >= 3,
                    "ids": [e.id for e in res.entries[0]], "scores": res.scores[0].tolist(),
                    "retrieval": res.trace[0]})
    run = tmp_path / "run"
    run.mkdir()
    traces_mod.write_traces(run / "traces.jsonl", raw, tree)
    summary = render_figures(snap, tmp_path / "out", run=run, max_points=100)
    assert "visits" in summary["files"] and summary["data"]["visits"]["n_queries"] == 6
    assert summary["data"]["trace_table"]["episode"] == "e1"  # the first successful episode
    hidden = [dict(r, retrieval={"candidates": 300}) for r in raw]  # a flat retriever: no tree visits
    traces_mod.write_traces(run / "traces.jsonl", hidden, tree)
    summary = render_figures(snap, tmp_path / "out2", run=run, max_points=100)
    assert "visits" in summary["skipped"] and "trace_table_md" in summary["files"]


def test_sweep_alpha_calls_the_eval_engine_and_plots(tmp_path, monkeypatch):
    import echo_vla.eval as eval_pkg
    from echo_vla.cli import app

    calls = []

    def fake_engine(alphas, **kw):  # stands in for the eval engine; the verb's wiring is what is tested
        calls.append((alphas, kw))
        return [{"alpha_0": a, "success_rate": 0.5 + a, "std": 0.01, "episodes": kw["episodes"] * 2} for a in alphas]

    monkeypatch.setattr(eval_pkg, "run_alpha_sweep", fake_engine, raising=False)
    res = CliRunner().invoke(app, ["sweep-alpha", "--out", str(tmp_path), "--alphas", "0.1,0,0.03",
                                   "--tasks", "metaworld:reach-v3", "--policy", "p", "--episodes", "4",
                                   "--seeds", "0,1"])
    assert res.exit_code == 0, res.output
    (alphas, kw), = calls
    assert alphas == [0.0, 0.03, 0.1] and kw["tasks"] == ["metaworld:reach-v3"] and kw["seeds"] == [0, 1]
    assert kw["out"] == tmp_path and kw["variant"] == "echo"
    saved = json.loads((tmp_path / "sweep_alpha.json").read_text())
    assert saved["chosen"] == 0.03 and [p["episodes"] for p in saved["points"]] == [8, 8, 8]
    assert "alpha_0 0.03     success 0.530" in res.output
    res = CliRunner().invoke(app, ["sweep-alpha", "--out", str(tmp_path), "--alphas", "0.1,0.1",
                                   "--tasks", "x", "--policy", "p"])
    assert res.exit_code != 0 and "distinct" in words(res.output)
