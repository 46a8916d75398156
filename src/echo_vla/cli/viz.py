"""``echo-vla viz``, ``echo-vla explore``, ``echo-vla sweep-alpha``, ``echo-vla report``: the paper's figures
from a memory bank and an eval run, a browsable HTML page of the tree, the alpha_0 sweep, and one report
page of a demo run (docs/viz.md)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

DEFAULT_LATENCY = Path("benchmarks/results/retrieval.json")


def register(app: typer.Typer) -> None:
    app.command(name="viz")(viz_cmd)
    app.command(name="explore")(explore_cmd)
    app.command(name="sweep-alpha")(sweep_alpha_cmd)
    app.command(name="report")(report_cmd)


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code=2)


def _parse_alphas(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"--alphas must be comma-separated numbers, got {text!r}") from None
    if not values or any(v < 0 for v in values) or len(set(values)) != len(values):
        raise typer.BadParameter("--alphas needs distinct non-negative values")
    return sorted(values)


def viz_cmd(
    bank: Path = typer.Argument(..., help="Memory bank directory, or a tree-snapshot JSON (docs/viz.md)."),
    out: Path = typer.Option(..., "--out", help="Folder for the PNGs, the trace table and figures.json."),
    run: Path | None = typer.Option(
        None, "--run", help="Eval run folder: traces.jsonl (visits, trace table) and/or sweep_alpha.json."
    ),
    latency: Path | None = typer.Option(
        None, "--latency", help=f"Benchmark rows for the latency figure [default: {DEFAULT_LATENCY} if present]."
    ),
    max_depth: int = typer.Option(5, "--max-depth", min=0, help="Deepest band of the icicle."),
    disk_depth: int | None = typer.Option(
        None, "--disk-depth", min=0, help="Deepest tree nodes drawn on the Poincaré disk [default: --max-depth]."
    ),
    max_points: int = typer.Option(3000, "--max-points", min=1, help="Memories drawn on the Poincaré disk."),
    chosen_alpha: float | None = typer.Option(
        None, "--chosen-alpha", help="alpha_0 to star when the sweep does not name one [default: 0.03]."
    ),
    min_recall: float = typer.Option(
        0.95, "--min-recall", min=0.0, max=1.0, help="Latency figure: fastest setting with at least this recall@10."
    ),
    top_k: int = typer.Option(3, "--top-k", min=1, help="Memories per keyframe in the trace table."),
    episode: str | None = typer.Option(
        None, "--episode", help="Episode of the trace table ('all' for every one) [default: first successful]."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the disk view's sample of memories."),
) -> None:
    """Draw a memory bank's figures (and a run's, with --run).

    The icicle, depth statistics and Poincaré disk; with --run / --latency also the retrieval visits,
    trace table, alpha_0 sweep and latency scaling."""
    from echo_vla.viz.adapter import load_bank
    from echo_vla.viz.report import render_figures

    if latency is None and DEFAULT_LATENCY.is_file():
        latency = DEFAULT_LATENCY
    try:
        tree = load_bank(bank)
        summary = render_figures(
            tree, out, run=run, latency=latency, max_depth=max_depth, disk_depth=disk_depth, max_points=max_points,
            chosen_alpha=chosen_alpha, min_recall=min_recall, top_k=top_k, trace_episode=episode, seed=seed,
        )
    except ValueError as exc:
        _fail(str(exc))
    d = summary["data"]
    typer.echo(f"bank: {d['n_memories']} memories, {d['n_nodes']} nodes, depth {d['max_depth']}")
    for name, fname in summary["files"].items():
        typer.echo(f"  {name:<15} {out / fname}")
    for name, why in summary["skipped"].items():
        typer.echo(f"  {name:<15} skipped: {why}")
    typer.echo(f"data behind the figures: {out / 'figures.json'}")


def report_cmd(
    run_dir: Path = typer.Argument(..., help="A demo run folder (summary.json, figures/)."),
    out: Path | None = typer.Option(None, "--out", help="HTML file to write [default: RUN_DIR/report.html]."),
) -> None:
    """Write a demo run's figures and its report.html.

    Success with 95% CIs, memory matters, lifelong, retrieval precision, alpha_0 sweep and latency, drawn
    into RUN_DIR/figures and gathered in one self-contained page that needs no network."""
    from echo_vla.viz.html_report import write_report
    from echo_vla.viz.report import render_result_figures

    summary_path = run_dir / "summary.json"
    try:
        if not summary_path.is_file():
            raise ValueError(f"no summary.json in {run_dir} (run `echo-vla demo --out {run_dir}` first)")
        summary = json.loads(summary_path.read_text())
        res = render_result_figures(summary, run_dir / "figures", run_dir=run_dir)
        path = write_report(run_dir, summary=summary, out=out)
    except ValueError as exc:
        _fail(str(exc))
    for name, fname in res["files"].items():
        typer.echo(f"  {name:<20} {run_dir / 'figures' / fname}")
    for name, why in res["skipped"].items():
        typer.echo(f"  {name:<20} skipped: {why}")
    typer.echo(f"{path} ({path.stat().st_size / 1024:.0f} KiB)")


def explore_cmd(
    bank: Path = typer.Argument(..., help="Memory bank directory, or a tree-snapshot JSON."),
    out: Path = typer.Option(Path("explorer.html"), "--out", help="HTML file to write."),
    run: Path | None = typer.Option(None, "--run", help="Eval run folder whose traces.jsonl gives node visit counts."),
    max_entries: int = typer.Option(
        500, "--max-entries-per-node", min=1, help="Entries a leaf lists in the page (sizes and search count all)."
    ),
    max_total: int = typer.Option(
        50_000, "--max-entries", min=1, help="Entries the whole page lists at most (keeps big banks openable)."
    ),
    title: str = typer.Option("ECHO memory tree", "--title", help="Page title."),
) -> None:
    """Write a self-contained HTML explorer of a memory tree.

    A zoomable icicle, each node's entries and an instruction search, in one page."""
    from echo_vla.viz.adapter import load_bank
    from echo_vla.viz.explorer import write_explorer
    from echo_vla.viz.runs import load_traces
    from echo_vla.viz.stats import node_visit_counts

    try:
        tree = load_bank(bank)
        visits = node_visit_counts(load_traces(run), tree) if run is not None else None
        path = write_explorer(tree, out, title=title, max_entries_per_node=max_entries,
                              max_entries_total=max_total, visits=visits)
    except ValueError as exc:
        _fail(str(exc))
    typer.echo(f"{path}: {tree.n_memories} memories, {len(tree)} nodes ({path.stat().st_size / 1024:.0f} KiB)")


def sweep_alpha_cmd(
    out: Path = typer.Option(..., "--out", help="Run folder: sweep_alpha.json and alpha_sweep.png go here."),
    alphas: str = typer.Option("0,0.01,0.03,0.05,0.1,0.3", "--alphas", help="Comma-separated alpha_0 values."),
    tasks: str | None = typer.Option(None, "--tasks", help="Comma-separated env specs (as for `echo-vla eval`)."),
    policy: Path | None = typer.Option(None, "--policy", help="Policy checkpoint folder (as for `echo-vla eval`)."),
    hae: Path | None = typer.Option(None, "--hae", help="HAE checkpoint folder."),
    memory: Path | None = typer.Option(None, "--memory", help="Memory bank folder."),
    pathway: Path | None = typer.Option(None, "--pathway", help="Trained ECHO pathway folder."),
    variant: str = typer.Option("echo", "--variant", help="ECHO variant evaluated at every alpha_0."),
    episodes: int = typer.Option(10, "--episodes", min=1, help="Trials per task and seed at every alpha_0."),
    seeds: str = typer.Option("0,1,2", "--seeds", help="Evaluation seeds (the std is over seeds)."),
    max_steps: int | None = typer.Option(None, "--max-steps", help="Step limit (default: the suite's official)."),
    chosen_alpha: float = typer.Option(0.03, "--chosen-alpha", help="alpha_0 to mark with the red star."),
    from_json: Path | None = typer.Option(
        None, "--from-json", help="Plot an existing sweep JSON instead of running the eval."
    ),
    train_episodes: Path | None = typer.Option(
        None, "--train-episodes", help="Episodes the pathway is retrained on at every alpha_0 (proj learns the "
        "residual's scale), e.g. runs/demo/demos/episodes; required unless --from-json."
    ),
    pathway_steps: int = typer.Option(400, "--pathway-steps", min=1, help="Pathway training steps per alpha_0."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bars."),
) -> None:
    """Evaluate and plot success against alpha_0.

    App. D.1a: runs echo_vla.eval.run_alpha_sweep at each --alphas value; with --from-json, plots a sweep that is
    already on disk instead."""
    from echo_vla.viz.figures import plot_alpha_sweep
    from echo_vla.viz.runs import load_sweep, parse_sweep

    try:
        if from_json is not None:
            sweep = load_sweep(from_json)
        else:
            if tasks is None or policy is None:
                raise typer.BadParameter("running the sweep needs --tasks and --policy (or plot one with --from-json)")
            try:
                from echo_vla.eval import run_alpha_sweep  # type: ignore[attr-defined]
            except ImportError:
                _fail("this echo-vla has no eval engine for sweeps (echo_vla.eval.run_alpha_sweep); "
                      "evaluate with `echo-vla eval --alpha-0 A` per value and plot with --from-json")
            out.mkdir(parents=True, exist_ok=True)
            points = run_alpha_sweep(
                _parse_alphas(alphas),
                tasks=[t.strip() for t in tasks.split(",") if t.strip()],
                policy=policy, hae=hae, memory=memory, pathway=pathway, variant=variant, episodes=episodes,
                seeds=[int(v) for v in seeds.split(",") if v.strip()], max_steps=max_steps, out=out,
                progress=not quiet, train_episodes=train_episodes, pathway_steps=pathway_steps,
            )
            sweep = parse_sweep(points, "run_alpha_sweep result")
        if sweep.chosen is None:
            sweep.chosen = chosen_alpha
    except ValueError as exc:
        _fail(str(exc))
    out.mkdir(parents=True, exist_ok=True)
    payload = {"points": [p.__dict__ for p in sweep.points], "chosen": sweep.chosen}
    (out / "sweep_alpha.json").write_text(json.dumps(payload, indent=1))
    fig = plot_alpha_sweep(sweep)
    fig.savefig(out / "alpha_sweep.png", dpi=150)
    for p in sweep.points:
        typer.echo(f"alpha_0 {p.alpha_0:<8g} success {p.success_rate:.3f} +- {p.std:.3f} ({p.episodes} episodes)")
    typer.echo(f"wrote {out / 'sweep_alpha.json'} and {out / 'alpha_sweep.png'}")
