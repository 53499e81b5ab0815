"""Metrics: the paper's closed-loop columns (Table III) and open-loop prediction metrics (Table I)."""

from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

import torch
from torch import Tensor

from capo.batch import SceneBatch

CLOSED_LOOP_COLUMNS = ("success_rate", "collisions", "timeouts", "speed", "jerk", "ade", "control_error")


def mean_se(values: Iterable[float]) -> tuple[float, float]:
    """Mean and standard error of the finite values (NaN, NaN when there are none)."""
    xs = [v for v in values if v is not None and math.isfinite(v)]
    if not xs:
        return float("nan"), float("nan")
    m = sum(xs) / len(xs)
    if len(xs) < 2:
        return m, float("nan")
    var = sum((x - m) ** 2 for x in xs) / (len(xs) - 1)
    return m, math.sqrt(var / len(xs))


def summarize(rows: Sequence[dict[str, Any]]) -> dict[str, float | int]:
    """Aggregate episode rows into the paper's columns with standard errors.

    success_rate is a percentage; collisions and timeouts are counts (their ``_se`` is
    the binomial standard error of the count).
    """
    n = len(rows)
    if n == 0:
        raise ValueError("no episode rows to summarize")
    out: dict[str, float | int] = {"episodes": n}
    for key, outcome in (("success_rate", "success"), ("collisions", "collision"), ("timeouts", "timeout")):
        hits = sum(r["outcome"] == outcome for r in rows)
        p = hits / n
        se = math.sqrt(p * (1 - p) / n)
        if key == "success_rate":
            out[key], out[key + "_se"] = 100.0 * p, 100.0 * se
        else:
            out[key], out[key + "_se"] = hits, n * se
    for key in ("speed", "jerk", "ade", "fde", "control_error"):
        out[key], out[key + "_se"] = mean_se(r[key] for r in rows)
    out["planner_fallbacks"] = sum(int(r.get("planner_fallbacks", 0)) for r in rows)
    out["prediction_fallbacks"] = sum(int(r.get("prediction_fallbacks", 0)) for r in rows)
    return out


@torch.no_grad()
def open_loop_metrics(predictor: Any, batch: SceneBatch, k: int = 10, miss_threshold: float = 2.0) -> dict[str, float]:
    """Table I metrics over the masked agents of a batch with recorded futures.

    ADE/FDE average over the K samples; minADE/minFDE take the best sample; miss rate
    is the share of samples whose final point is farther than ``miss_threshold`` (m);
    NLL (nats per agent) where the predictor has a likelihood.
    """
    if batch.agents_future is None:
        raise ValueError("open-loop metrics need batch.agents_future")
    mask = batch.mask
    if not mask.any():
        raise ValueError("the batch has no valid agent")
    samples = predictor.sample(batch, k)  # [B, N, K, T, 2]
    err = (samples - batch.agents_future[:, :, None]).norm(dim=-1)  # [B, N, K, T]
    ade_k, fde_k = err.mean(dim=-1), err[..., -1]
    sel = lambda x: x[mask]  # noqa: E731
    out = {
        "ade": sel(ade_k.mean(-1)).mean().item(),
        "fde": sel(fde_k.mean(-1)).mean().item(),
        "min_ade": sel(ade_k.min(-1).values).mean().item(),
        "min_fde": sel(fde_k.min(-1).values).mean().item(),
        "miss_rate": sel((fde_k > miss_threshold).float().mean(-1)).mean().item(),
    }
    if getattr(predictor, "has_likelihood", False):
        out["nll"] = -sel(predictor.log_prob(batch)).mean().item()
    return out


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``x`` over ``mask`` (0 when empty)."""
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)
