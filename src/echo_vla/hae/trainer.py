"""Training loop of the hyperbolic autoencoder (App. A.2): AdamW, validation, early stopping, NaN guard."""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field

import torch
from tqdm.auto import tqdm

from echo_vla.hae.config import HAEConfig
from echo_vla.hae.losses import LOSS_TERMS, hae_loss
from echo_vla.hae.model import HyperbolicAutoencoder


class HAETrainingError(RuntimeError):
    """Training cannot continue (e.g. the loss stays non-finite); the message says why."""


@dataclass
class TrainHistory:
    """What :func:`train_hae` did: one record per evaluation, plus the outcome.

    ``records[i]`` has ``step`` and the mean training terms since the previous record (``train_<term>``)
    and, when there is a validation split, ``val_<term>``; ``val_indices`` are the held-out pair rows. ``best_step`` is the step whose weights the
    model holds at the end (the best validation loss, or the last step without a validation split).
    """

    config: dict
    n_train: int
    n_val: int
    records: list[dict] = field(default_factory=list)
    steps: int = 0
    best_step: int = 0
    best_val_loss: float | None = None
    val_indices: list[int] = field(default_factory=list)
    nonfinite_steps: int = 0
    stopped_early: bool = False
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def _check_pairs(model: HyperbolicAutoencoder, parents, children, recon) -> None:
    for name, t in (("parents", parents), ("children", children)) + (
        (("recon", recon),) if recon is not None else ()
    ):
        if not isinstance(t, torch.Tensor) or not t.is_floating_point() or t.ndim != 2:
            desc = (
                f"{t.dtype} tensor of shape {tuple(t.shape)}"
                if isinstance(t, torch.Tensor)
                else type(t).__name__
            )
            raise ValueError(f"{name} must be a floating-point [N, in_dim] tensor, got {desc}")
        if t.shape[1] != model.in_dim:
            raise ValueError(f"{name} has width {t.shape[1]} but the model's in_dim is {model.in_dim}")
        bad = (~torch.isfinite(t)).any(dim=1)
        if bool(bad.any()):
            rows = bad.nonzero().flatten()[:5].tolist()
            raise ValueError(f"{name} has {int(bad.sum())} row(s) with NaN or Inf (first: {rows})")
    if parents.shape != children.shape:
        raise ValueError(
            f"parents and children must be paired (same shape), got {tuple(parents.shape)} and {tuple(children.shape)}"
        )
    if parents.shape[0] < 2:
        raise ValueError(f"need at least 2 parent-child pairs to train, got {parents.shape[0]}")


def _split(n: int, fraction: float, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    perm = torch.randperm(n, generator=g)
    n_val = min(int(round(fraction * n)), n - 1)
    return perm[n_val:], perm[:n_val]


def _param_groups(model: HyperbolicAutoencoder, weight_decay: float) -> list[dict]:
    # Decay only weight matrices: biases, the tangent scale and the curvature are excluded (as in MERU).
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (decay if p.ndim >= 2 and name not in ("log_alpha", "log_c") else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


class _Batches:
    """Endless shuffled mini-batches of row indices (each epoch a new permutation)."""

    def __init__(self, rows: torch.Tensor, batch_size: int, g: torch.Generator) -> None:
        self.rows, self.batch_size, self.g = rows, min(batch_size, len(rows)), g
        self.order, self.pos = rows[torch.randperm(len(rows), generator=g)], 0

    def next(self) -> torch.Tensor:
        if self.pos + self.batch_size > len(self.order):
            self.order, self.pos = self.rows[torch.randperm(len(self.rows), generator=self.g)], 0
        out = self.order[self.pos : self.pos + self.batch_size]
        self.pos += self.batch_size
        return out


@torch.no_grad()
def _evaluate(model, parents, children, recon, rows, recon_rows, config) -> dict[str, float]:
    was_training = model.training
    model.eval()
    sums = dict.fromkeys(LOSS_TERMS, 0.0)
    n = 0
    bs = config.batch_size
    recon_chunks = (
        torch.tensor_split(recon_rows, max(1, math.ceil(len(rows) / bs))) if recon is not None else None
    )
    for i, chunk in enumerate(torch.split(rows, bs)):
        extra = recon[recon_chunks[i]] if recon_chunks is not None else None
        terms = hae_loss(model, parents[chunk], children[chunk], config, extra)
        for k in LOSS_TERMS:
            sums[k] += float(terms[k]) * len(chunk)
        n += len(chunk)
    model.train(was_training)
    return {k: v / n for k, v in sums.items()}


def train_hae(
    model: HyperbolicAutoencoder,
    parents: torch.Tensor,
    children: torch.Tensor,
    config: HAEConfig | None = None,
    recon: torch.Tensor | None = None,
) -> TrainHistory:
    """Train ``model`` in place on paired ``[N, in_dim]`` parent / child hidden states (App. A.2).

    Row i of ``parents`` and ``children`` is one task / sub-goal pair; ``recon`` optional extra
    ``[M, in_dim]`` states for the reconstruction term only. A ``config.val_fraction`` of the pairs (and of
    ``recon``) is held out; every ``config.eval_every`` steps the validation loss is measured, the best
    weights are kept, and training stops after ``config.patience`` evaluations without improvement. A step
    whose loss or gradient is not finite is skipped and counted; ``config.max_consecutive_nonfinite`` in a
    row raise :class:`HAETrainingError`. The input normaliser is fitted on the training split unless the
    model already has one (e.g. when fine-tuning a loaded checkpoint). Randomness (split, batches, dropout)
    comes from ``config.seed`` and leaves the global RNG untouched. The model is left in eval mode.
    """
    config = config or HAEConfig()
    config.validate()
    _check_pairs(model, parents, children, recon)
    start = time.perf_counter()
    device = next(model.parameters()).device
    parents, children = (
        parents.to(device=device, dtype=torch.float32),
        children.to(device=device, dtype=torch.float32),
    )
    if recon is not None:
        recon = recon.to(device=device, dtype=torch.float32)

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        g = torch.Generator().manual_seed(config.seed)
        train_rows, val_rows = _split(parents.shape[0], config.val_fraction, g)
        if recon is not None and recon.shape[0] > 0:
            recon_train, recon_val = (
                _split(recon.shape[0], config.val_fraction, g)
                if recon.shape[0] > 1
                else (torch.arange(1), torch.arange(0))
            )
        else:
            recon, recon_train, recon_val = None, None, None
        if config.fit_normalizer and not bool(model.normalizer_fitted):
            fit_on = [parents[train_rows], children[train_rows]] + (
                [recon[recon_train]] if recon is not None else []
            )
            model.fit_normalizer(torch.cat(fit_on))

        history = TrainHistory(
            config=config.to_dict(),
            n_train=len(train_rows),
            n_val=len(val_rows),
            val_indices=sorted(val_rows.tolist()),
        )
        opt = torch.optim.AdamW(_param_groups(model, config.weight_decay), lr=config.lr)
        params = [p for p in model.parameters() if p.requires_grad]
        batches = _Batches(train_rows, config.batch_size, g)
        recon_batches = (
            _Batches(recon_train, config.batch_size, g) if recon is not None and len(recon_train) else None
        )
        best_state, best_val, bad_evals, consecutive = None, math.inf, 0, 0
        window = dict.fromkeys(LOSS_TERMS, 0.0)
        window_n = 0
        model.train()
        bar = tqdm(total=config.max_steps, desc="train-hae", disable=not config.progress, leave=False)
        try:
            for step in range(1, config.max_steps + 1):
                rows = batches.next()
                extra = recon[recon_batches.next()] if recon_batches is not None else None
                opt.zero_grad(set_to_none=True)
                terms = hae_loss(model, parents[rows], children[rows], config, extra)
                total = terms["total"]
                ok = bool(torch.isfinite(total))
                if ok:
                    total.backward()
                    grad_norm = torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
                    ok = bool(torch.isfinite(grad_norm))
                if not ok:
                    history.nonfinite_steps += 1
                    consecutive += 1
                    opt.zero_grad(set_to_none=True)
                    if consecutive >= config.max_consecutive_nonfinite:
                        raise HAETrainingError(
                            f"loss or gradient was not finite for {consecutive} consecutive steps (step {step}); "
                            "check the inputs for extreme values or lower the learning rate"
                        )
                else:
                    consecutive = 0
                    opt.step()
                    model.clamp_parameters_()
                    for k in LOSS_TERMS:
                        window[k] += float(terms[k].detach())
                    window_n += 1
                history.steps = step
                bar.update(1)
                if step % config.eval_every == 0 or step == config.max_steps:
                    record = {"step": step}
                    record.update(
                        {f"train_{k}": (window[k] / window_n if window_n else math.nan) for k in LOSS_TERMS}
                    )
                    window, window_n = dict.fromkeys(LOSS_TERMS, 0.0), 0
                    if len(val_rows):
                        val = _evaluate(model, parents, children, recon, val_rows, recon_val, config)
                        record.update({f"val_{k}": v for k, v in val.items()})
                        score = val["total"]
                    else:
                        score = record["train_total"]
                    history.records.append(record)
                    bar.set_postfix(loss=f"{score:.4f}")
                    if math.isfinite(score) and score < best_val - config.min_delta:
                        best_val, bad_evals, history.best_step = score, 0, step
                        best_state = copy.deepcopy(model.state_dict()) if len(val_rows) else None
                    else:
                        bad_evals += 1
                        if len(val_rows) and bad_evals >= config.patience:
                            history.stopped_early = True
                            break
        finally:
            bar.close()
            model.eval()
        if best_state is not None:
            model.load_state_dict(best_state)
        elif not len(val_rows):
            history.best_step = history.steps
        history.best_val_loss = best_val if (len(val_rows) and math.isfinite(best_val)) else None
        history.seconds = time.perf_counter() - start
    return history
