"""Pure score and loss functions of the baselines (specs/baselines.md §2–§5), on torch tensors.

Shapes: B episodes, T calls (padded, with a bool ``mask`` (B, T) of real calls), D feature width.
Higher score always means "more likely to fail".
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def masked_cumsum(p: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """SAFE-MLP's cumulative score s(t) = Σ_{τ≤t} p_τ over real calls: (B, T), (B, T) -> (B, T) (0 on padding)."""
    return torch.cumsum(p * mask.to(p.dtype), dim=1) * mask.to(p.dtype)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-sequence mean over real calls: (B, T), (B, T) -> (B,)."""
    m = mask.to(x.dtype)
    return (x * m).sum(1) / m.sum(1).clamp(min=1.0)


def safe_class_weights(labels: torch.Tensor) -> tuple[float, float]:
    """SAFE's (w_succ, w_fail) = (1/f_succ, 1/f_fail) with f_c = (count_c + 1)/N from training labels (N,)."""
    n = float(labels.numel())
    n_fail = float((labels > 0.5).sum())
    return n / (n - n_fail + 1.0), n / (n_fail + 1.0)


def weighted_monitor_loss(per_seq: torch.Tensor, labels: torch.Tensor, w_succ: float, w_fail: float) -> torch.Tensor:
    """SAFE's monitor loss (w_fail·Σ_fail + w_succ·Σ_succ)/B over per-sequence losses: (B,), (B,) -> ()."""
    fail = labels > 0.5
    return (w_fail * per_seq[fail].sum() + w_succ * per_seq[~fail].sum()) / per_seq.numel()


def safe_mlp_sequence_loss(cum: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """SAFE-MLP per-sequence loss: mean relu(s(t)) for successes, mean −s(t) for failures: (B, T) -> (B,)."""
    succ = masked_mean(F.relu(cum), mask)
    fail = masked_mean(-cum, mask)
    return torch.where(labels > 0.5, fail, succ)


def safe_lstm_sequence_loss(p: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """SAFE-LSTM per-sequence loss: masked mean per-call BCE of p(t) against the label (failure = 1): -> (B,)."""
    target = labels[:, None].expand_as(p).to(p.dtype)
    bce = F.binary_cross_entropy(p.clamp(1e-7, 1 - 1e-7), target, reduction="none")
    return masked_mean(bce, mask)


def l2_penalty(module: torch.nn.Module) -> torch.Tensor:
    """Σ‖W‖² over all non-bias parameters (ndim ≥ 2) of a module: -> ()."""
    terms = [(p**2).sum() for p in module.parameters() if p.ndim >= 2]
    return torch.stack(terms).sum() if terms else torch.zeros(())


def rnd_error(pred: torch.Tensor, target: torch.Tensor, reduce: str = "mean") -> torch.Tensor:
    """RND error per sample: the L2 distance over the last dim, then mean or sum over the other non-batch dims.

    pred, target (N, *, K) -> (N,). For an MLP (N, K) it is ‖f̂(x) − f(x)‖₂ (ReDiffuser). FAIL-Detect's RND-OtAt
    has (N, H, Da): the per-position L2 over Da, *summed* over H for its score and averaged for its loss.
    """
    err = torch.linalg.vector_norm(pred - target, dim=-1)
    if err.ndim == 1:
        return err
    err = err.flatten(1)
    return err.sum(1) if reduce == "sum" else err.mean(1)


def logpzo_score(obs: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
    """FAIL-Detect's logpZO: z = O + v̂(O, t=0) (one Euler step to noise), score ‖z‖² per sample: (N, ...) -> (N,)."""
    return ((obs + velocity) ** 2).flatten(1).sum(1)


def flow_matching_pair(x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rectified-flow training pair: x_t = x0 + t(x1 − x0) and target v = x1 − x0: x0, x1 (N, ...), t (N,)."""
    tt = t.view(-1, *([1] * (x0.ndim - 1)))
    return x0 + tt * (noise - x0), noise - x0


def gaussian_nll(x: torch.Tensor, mean: torch.Tensor, log_var: torch.Tensor) -> torch.Tensor:
    """Mean over the last dim of the diagonal-Gaussian negative log-likelihood (without log 2π): (…, D) -> (…)."""
    return 0.5 * (log_var + (x - mean) ** 2 * torch.exp(-log_var)).mean(-1)


def running_max(s: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Max-so-far score m(t) = max_{τ≤t} s(τ): (B, T) or (T,) -> same shape (padding left as is)."""
    out = torch.cummax(s, dim=-1).values
    return out if mask is None else torch.where(mask, out, s)
