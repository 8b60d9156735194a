"""Temperature scaling (Guo et al. 2017): one scalar that makes softmax probabilities honest.

The network's ranking is left alone; only its confidence changes. The temperature is
fitted by minimising the validation negative log-likelihood over log T (so T stays
positive), within bounds: with a handful of validation videos all classified right, the
unbounded optimum is T -> 0, an overconfident classifier, so T is kept in [0.5, 10].
Two experts (the network and the demo's changes head) are pooled with a weight each,
fitted the same way (:func:`fit_pool_weights`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

T_BOUNDS = (0.5, 10.0)


def fit_temperature(
    logits: torch.Tensor, labels: torch.Tensor, bounds: tuple[float, float] = T_BOUNDS
) -> float:
    """The temperature T minimising NLL(softmax(logits / T), labels), within ``bounds``."""
    if len(labels) == 0:
        return 1.0
    logits = logits.detach().double()
    lo, hi = torch.log(torch.tensor(bounds, dtype=torch.float64))
    # NLL in log T is smooth and one-dimensional: a dense grid then golden-section search
    # is robust where LBFGS can stall on flat, perfectly separated data.
    grid = torch.linspace(float(lo), float(hi), 200, dtype=torch.float64)
    nll = torch.stack([F.cross_entropy(logits / torch.exp(g), labels) for g in grid])
    k = int(torch.argmin(nll))
    a, b = grid[max(0, k - 1)], grid[min(len(grid) - 1, k + 1)]
    ratio = (5**0.5 - 1) / 2
    for _ in range(40):
        c, d = b - ratio * (b - a), a + ratio * (b - a)
        if F.cross_entropy(logits / torch.exp(c), labels) < F.cross_entropy(logits / torch.exp(d), labels):
            b = d
        else:
            a = c
    return float(torch.exp((a + b) / 2))


def expected_calibration_error(probs: torch.Tensor, labels: torch.Tensor, bins: int = 10) -> float:
    """ECE: the mean |accuracy - confidence| over equal-width confidence bins, weighted."""
    if len(labels) == 0:
        return 0.0
    conf, pred = probs.max(dim=1)
    correct = (pred == labels).double()
    edges = torch.linspace(0, 1, bins + 1)
    ece = 0.0
    for i in range(bins):
        m = (conf > edges[i]) & (conf <= edges[i + 1])
        if m.any():
            ece += float(m.double().mean()) * abs(float(correct[m].mean()) - float(conf[m].double().mean()))
    return ece


#: the second expert's weight relative to the first is searched over this range
POOL_RATIO_BOUNDS = (0.25, 4.0)


def fit_pool_weights(
    first_log_p: torch.Tensor, second_log_p: torch.Tensor, labels: torch.Tensor, steps: int = 25
) -> tuple[float, float]:
    """The weights (a, b) of a calibrated logarithmic pool of two experts'
    log-probabilities, softmax(a * first + b * second).

    In two steps, so that validation videos all classified right cannot drive the weights
    up to certainty: the ratio b / a minimising the NLL with the weights summing to two (a
    grid over ``POOL_RATIO_BOUNDS``: it decides which expert leads where they disagree),
    then a temperature for that sum, at least 1: two calibrated experts are not sharpened
    further. (Sharpened to the bound, T = 0.5, on 40 validation videos all right, the
    product gave a task-6 demo that both experts misread 0.001 %, too little for its
    template's reading to settle it in the cell.)"""
    if len(labels) == 0:
        return 1.0, 1.0
    first, second = first_log_p.detach().double(), second_log_p.detach().double()
    lo, hi = (float(torch.log(torch.tensor(b))) for b in POOL_RATIO_BOUNDS)

    def pooled(ratio: float) -> torch.Tensor:
        return (2.0 * first + 2.0 * ratio * second) / (1.0 + ratio)

    ratios = [float(r) for r in torch.exp(torch.linspace(lo, hi, steps, dtype=torch.float64))]
    ratio = min(ratios, key=lambda r: float(F.cross_entropy(pooled(r), labels)))
    t = fit_temperature(pooled(ratio), labels, bounds=(1.0, T_BOUNDS[1]))
    return 2.0 / ((1.0 + ratio) * t), 2.0 * ratio / ((1.0 + ratio) * t)
