"""Load a policy + ECHO stack from checkpoint folders, and sweep the injection strength alpha_0 (App. D.1a)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .protocols import ProtocolConfig, VariantSpec, evaluate
from .results import markdown_table, write_json


@dataclass
class Stack:
    """A TinyPi0 policy, optionally with an ``EchoMemory`` over an open ``MemoryBank`` (close it after use)."""

    policy: Any
    echo: Any | None = None
    bank: Any | None = None

    def batch_policy(self, seed: int, record_traces: bool = False) -> Any:
        from .rollouts import TinyPi0BatchPolicy

        return TinyPi0BatchPolicy(self.policy, self.echo, seed=seed, record_traces=record_traces)

    def close(self) -> None:
        if self.bank is not None:
            self.bank.close()
            self.bank = None


def load_stack(policy: str | Path, *, variant: str = "echo", hae: str | Path | None = None,
               memory: str | Path | None = None, pathway: str | Path | None = None) -> Stack:
    """Open the checkpoints a variant needs: ``vanilla`` needs only the policy; the others the HAE, the
    memory bank and the trained pathway (e.g. ``runs/demo/{hae/hae, memory/consolidated, pathway/echo}``)."""
    from echo_vla.policies.tiny_pi0 import TinyPi0

    if not Path(policy).is_dir():
        raise ValueError(f"policy {policy}: no TinyPi0 checkpoint folder there (for LeRobot checkpoints and "
                         "remote servers see docs/eval.md)")
    pol = TinyPi0.load(policy).eval()
    if variant == "vanilla":
        return Stack(pol)
    missing = [n for n, v in (("hae", hae), ("memory", memory), ("pathway", pathway)) if v is None]
    if missing:
        raise ValueError(f"variant {variant!r} needs {', '.join('--' + m for m in missing)}")
    from echo_vla.fusion import EchoMemory
    from echo_vla.hae import load_hae
    from echo_vla.memory.store import MemoryBank

    h = load_hae(hae)
    bank = MemoryBank.open(memory)
    try:
        echo = EchoMemory.load(pathway, h, memory=bank, variant=variant, consolidate_on_end=False)
    except Exception:
        bank.close()
        raise
    return Stack(pol, echo, bank)


def run_alpha_sweep(alphas: Sequence[float], *, tasks: Sequence[str], policy: str | Path, hae: Any = None,
                    memory: Any = None, pathway: Any = None, variant: str = "echo", episodes: int = 10,
                    seeds: Sequence[int] = (0, 1, 2), max_steps: int | None = None, out: str | Path | None = None,
                    progress: bool = True, replan_every: int = 5, train_episodes: str | Path | None = None,
                    pathway_steps: int = 400, seed: int = 0) -> list[dict[str, Any]]:
    """Evaluate one variant at each ``alpha_0`` (same episodes, seeds and bank), retraining the pathway
    (alignment, gate, proj) at every value on ``train_episodes`` with the policy frozen: proj learns the
    scale of the residual it receives, so changing alpha_0 under a proj trained for another value would
    measure a mis-scaled residual, not the injection strength. Returns ``[{"alpha_0", "success_rate", "std",
    "episodes", "val_loss", "base_val_loss"}, ...]`` and writes ``sweep_results.json`` into ``out``."""
    from dataclasses import replace

    if not alphas:
        raise ValueError("the sweep needs at least one alpha_0 value")
    bad = [a for a in alphas if not 0.0 <= float(a) <= 1.0]
    if bad:
        raise ValueError(f"alpha_0 values must lie in [0, 1], got {bad}")
    if train_episodes is None:
        raise ValueError("the sweep retrains the pathway at every alpha_0: pass the episodes to train it on "
                         "(--train-episodes, e.g. runs/demo/demos/episodes)")
    from echo_vla.envs import read_episodes
    from echo_vla.fusion import EchoMemory
    from echo_vla.training import PathwayTrainConfig, train_memory_pathway

    train = [e for e in read_episodes(train_episodes) if e.success]
    if not train:
        raise ValueError(f"{train_episodes}: no successful episode to train the pathway on")
    protocol = ProtocolConfig(tasks=list(tasks), seeds=list(seeds), episodes=episodes, max_steps=max_steps,
                              replan_every=replan_every)
    stack = load_stack(policy, variant=variant, hae=hae, memory=memory, pathway=pathway)
    points, results = [], []
    try:
        if stack.echo is None:
            raise ValueError("the vanilla variant has no injection to sweep")
        base = stack.echo
        for a in alphas:
            echo = EchoMemory(base.hae, base.expert_dim, memory=stack.bank, config=replace(base.config, alpha_0=float(a)))
            hist = train_memory_pathway(echo, stack.policy, train, PathwayTrainConfig(
                steps=pathway_steps, seed=seed, stride=replan_every, progress=progress))
            stack.echo = echo
            r = evaluate(VariantSpec(f"alpha_0={a:g}", stack.batch_policy), protocol, progress=progress)
            results.append(r)
            points.append({"alpha_0": float(a), "success_rate": r.success_rate, "std": r.std, "episodes": r.episodes,
                           "val_loss": hist["val_loss"][-1], "base_val_loss": hist["base_val_loss"]})
    finally:
        stack.close()
    if out is not None:
        write_json(Path(out) / "sweep_results.json", [r.to_json() for r in results])
        (Path(out) / "sweep_results.md").write_text(markdown_table(results, title="alpha_0 sweep"))
    return points
