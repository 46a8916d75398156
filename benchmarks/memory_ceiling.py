"""The retrieval ceiling of the memory-matters benchmark (docs/eval.md "Where the goal is lost").

On a finished ``run_memory_matters`` run folder (``make demo`` writes ``runs/demo/memory_matters``), trains the
ECHO pathway once per arm with the same policy, HAE, bank, initialisation, steps and alpha_0, and reports its
validation flow-matching loss on the ``val`` configurations:

* ``retrieved``: memories from the bank's cone tree, each match read as itself (the paper's reading,
  ``EchoConfig.lookahead="none"``);
* ``outcome``: the same search, each match read at its episode's last sub-goal memory
  (``lookahead="outcome"``);
* ``start_outcome``: asked with the episode's first frame against the bank's ``start`` memories, each match
  read at its outcome (``query="episode_start"``, ``lookahead="outcome"``: what the ``pathway`` stage runs);
* ``start_match``: ``start_outcome`` with s_t taken from the start match at temperature ``--match-tau``
  (``EchoConfig.match_tau``): a lookup whose best start match is another configuration injects (almost)
  nothing;
* ``goal_memory``: retrieval replaced by an oracle that hands over the memory of the configuration's *last*
  sub-goal (the ``success`` transition: the hand or the object at the hidden goal) from the other demo of the
  same configuration. It needs the configuration's name, so it exists only offline: it measures what the
  fusion pathway could do with perfect retrieval, never a result.

    python benchmarks/memory_ceiling.py --run runs/demo/memory_matters --steps 3000 --alpha 1 --lr 3e-4

Writes ``benchmarks/results/memory_ceiling.json`` (``--out``). About 6 minutes per arm at 3,000 steps on a
2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from echo_vla import geometry
from echo_vla.envs import read_episodes
from echo_vla.eval import memory_matters as mm
from echo_vla.fusion import EchoConfig, EchoMemory
from echo_vla.hae import load_hae
from echo_vla.memory import EntryList, MemoryBank, SearchResult
from echo_vla.policies.tiny_pi0 import TinyPi0
from echo_vla.training import PathwayTrainConfig, train_memory_pathway


class GoalMemoryOracle:
    """A ``Retriever`` that answers every query of an episode with the memory of the last sub-goal of the other
    demos of that episode's configuration (nearest first). It reads the episode from the ``EchoMemory`` it is
    bound to (``train_memory_pathway`` sets ``episode_id`` per episode before it retrieves)."""

    def __init__(self, bank: MemoryBank) -> None:
        table = bank.tree.table
        self.table, self.c, self.echo = table, float(bank.tree.c), None
        self.empty_queries = 0  # queries whose configuration has no other demo in the bank
        self.z = np.asarray(table.z, dtype=np.float32)
        episodes, steps = table.episode_id.to_list(), np.asarray(table.step)
        last: dict[str, int] = {}
        for row, (ep, st) in enumerate(zip(episodes, steps, strict=True)):
            if ep not in last or st > steps[last[ep]]:
                last[ep] = row
        self.final_rows: dict[str, list[tuple[str, int]]] = {}
        for ep, row in last.items():
            self.final_rows.setdefault(mm.config_of_episode(ep), []).append((ep, row))

    def search(self, query: torch.Tensor, k: int) -> SearchResult:
        q = query.reshape(-1, query.shape[-1]).float()
        ep = self.echo.episode_id
        rows = np.array([r for e, r in self.final_rows.get(mm.config_of_episode(ep), []) if e != ep], dtype=np.int64)
        entries, scores, vectors = [], [], []
        self.empty_queries += 0 if rows.size else q.shape[0]
        for b in range(q.shape[0]):
            d = geometry.dist(q[b : b + 1], torch.from_numpy(self.z[rows]), c=self.c) if rows.size else torch.zeros(0)
            order = torch.argsort(d)[:k].numpy()
            entries.append(EntryList(self.table, rows[order]))
            scores.append(torch.exp(-d[order]).numpy())
            vectors.append(self.z[rows[order]])
        return SearchResult.stack(entries, scores, [{} for _ in entries], vectors, q.shape[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, default=Path("runs/demo/memory_matters"))
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--alpha", type=float, default=1.0)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a MemoryMattersConfig field the run was made with (e.g. pathway_draws=2)")
    ap.add_argument("--arms", default="retrieved,outcome,start_outcome,start_match,goal_memory")
    ap.add_argument("--match-tau", type=float, default=1e-3, help="EchoConfig.match_tau of the start_match arm")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/memory_ceiling.json"))
    args = ap.parse_args()
    for stage in ("policy", "hae", "memory"):
        if not (args.run / stage / "stage.json").is_file():
            raise SystemExit(f"{args.run} has no finished {stage!r} stage: run the benchmark (make demo) first")
    torch.set_num_threads(1)
    cfg = mm.MemoryMattersConfig().override(args.set)
    policy = TinyPi0.load(args.run / "policy" / "policy").eval()
    hae = load_hae(args.run / "hae" / "first_frame")

    def hidden(role: str) -> list[Any]:
        return mm.with_policy_hidden(policy, list(read_episodes(mm.role_demo_dir(args.run, role))))

    train_eps = [ep for role in mm.pathway_role_names(cfg.pathway_draws) for ep in hidden(role)]
    val_eps = hidden("val")
    tmp = Path(tempfile.mkdtemp())
    shutil.copytree(args.run / "memory" / "first_frame_train", tmp / "bank")  # the benchmark may hold its lock
    bank = MemoryBank.open(tmp / "bank")
    results: dict[str, Any] = {}
    try:
        for arm in args.arms.split(","):
            torch.manual_seed(cfg.seed)
            ec = EchoConfig(variant="echo", k_ret=cfg.k_ret, alpha_0=args.alpha, latent_dim=cfg.latent_dim,
                            consolidate_on_end=False, exclude_same_episode=True,
                            lookahead="outcome" if arm in ("outcome", "start_outcome", "start_match") else "none",
                            query="episode_start" if arm in ("start_outcome", "start_match") else "current",
                            match_tau=args.match_tau if arm == "start_match" else None)
            oracle = GoalMemoryOracle(bank) if arm == "goal_memory" else None
            echo = EchoMemory(hae, policy.config.expert_width, memory=bank, config=ec, retriever=oracle)
            if oracle is not None:
                oracle.echo = echo
            t0 = time.perf_counter()
            hist = train_memory_pathway(echo, policy, train_eps, PathwayTrainConfig(
                steps=args.steps, lr=args.lr, seed=cfg.seed, stride=cfg.replan_every, eval_every=500),
                val_episodes=val_eps)
            results[arm] = {"val_loss": hist["val_loss"], "step": hist["step"], "base_val_loss": hist["base_val_loss"],
                            "seconds": round(time.perf_counter() - t0, 1)}
            if oracle is not None:
                results[arm]["queries_without_memory"] = oracle.empty_queries
            print(f"{arm:<12} val loss {' '.join(f'{v:.4f}' for v in hist['val_loss'])} "
                  f"(frozen base {hist['base_val_loss']:.4f})", flush=True)
    finally:
        bank.close()
        shutil.rmtree(tmp, ignore_errors=True)
    out = {"run": str(args.run), "steps": args.steps, "alpha_0": args.alpha, "lr": args.lr,
           "pathway_configurations_per_task": cfg.pathway_configs * cfg.pathway_draws,
           "train_episodes": len(train_eps), "val_episodes": len(val_eps), "arms": results,
           "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread",
           "date": datetime.now(UTC).strftime("%Y-%m-%d")}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
