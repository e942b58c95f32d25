"""How well a rendered object surface agrees with an observed depth image: the score of the training-free
``geometric`` model, and the depth shift that puts a hypothesis at the observed depth.

A rendered surface sample (pixel or point) at depth ``z`` whose observed depth at the same pixel is ``o``:

* ``|o − z| < τ``: **agrees** — counts for, with weight ``1 − (|o − z| / τ)²``;
* ``o > z + τ``: the rendering lies in front of space the sensor saw as **free** — counts against;
* ``o < z − τ``: something observed is **in front** of it (occlusion) — counts neither way;
* ``o`` missing (0): counts neither way.

``agreement = Σ weights / (n_agree + n_free)`` in [0, 1] (0 when fewer than ``min_samples`` samples agree or
conflict). The samples that are not occluded form the *visible silhouette*; the IoU of its box with the
detection box (:mod:`megapose_core.geometry.boxes`) is the second factor of a full estimate's score.
"""
from __future__ import annotations

import dataclasses

import torch

MIN_SAMPLES = 20


@dataclasses.dataclass
class Agreement:
    """Per hypothesis [B]: ``score`` in [0, 1], ``n_agree``, ``n_free`` (conflicts), ``n_occluded``; and the
    [B, N] bool ``visible`` samples (rendered, not occluded)."""

    score: torch.Tensor
    n_agree: torch.Tensor
    n_free: torch.Tensor
    n_occluded: torch.Tensor
    visible: torch.Tensor


def depth_agreement(rendered: torch.Tensor, observed: torch.Tensor, tau: torch.Tensor | float,
                    min_samples: int = MIN_SAMPLES) -> Agreement:
    """Agreement of rendered and observed depth (module docstring).

    Args:
        rendered: [B, N] rendered depth (metres, 0 = not rendered).
        observed: [B, N] or [N] observed depth at the same pixels (metres, 0 = missing).
        tau: agreement band (metres), a float or [B].

    Returns:
        :class:`Agreement`.
    """
    tau = torch.as_tensor(tau, dtype=rendered.dtype).reshape(-1, 1)
    observed = observed.expand_as(rendered)
    on = rendered > 0
    seen = on & (observed > 0)
    diff = observed - rendered
    agree = seen & (diff.abs() < tau)
    free = seen & (diff >= tau)
    occluded = seen & (diff <= -tau)
    weight = torch.where(agree, 1 - (diff / tau) ** 2, torch.zeros_like(diff)).sum(1)
    n_agree, n_free = agree.sum(1), free.sum(1)
    denom = (n_agree + n_free).to(rendered.dtype)
    score = torch.where(denom >= min_samples, weight / denom.clamp_min(1), torch.zeros_like(weight))
    return Agreement(score=score, n_agree=n_agree, n_free=n_free, n_occluded=occluded.sum(1),
                     visible=on & ~occluded)


def depth_shift(rendered: torch.Tensor, observed: torch.Tensor, window: torch.Tensor | float,
                min_samples: int = MIN_SAMPLES) -> torch.Tensor:
    """Depth offset δ [B] that best moves each rendered surface onto the observed one.

    δ is the median of ``o − z`` over rendered pixels with a measurement, then again over those within
    ``window`` of that first median (background behind and occluders in front drop out). Hypotheses
    with fewer than ``min_samples`` such pixels get δ = 0.

    Args:
        rendered: [B, N] metres (0 = not rendered); observed: [B, N] or [N] metres (0 = missing).
        window: metres, a float or [B].
    """
    window = torch.as_tensor(window, dtype=rendered.dtype).reshape(-1, 1)
    observed = observed.expand_as(rendered)
    seen = (rendered > 0) & (observed > 0)
    diff = torch.where(seen, observed - rendered, torch.full_like(rendered, float("nan")))
    first = torch.nanmedian(diff, dim=1).values
    near = seen & ((diff - first[:, None]).abs() < window)
    second = torch.nanmedian(torch.where(near, diff, torch.full_like(diff, float("nan"))), dim=1).values
    shift = torch.where(near.sum(1) >= min_samples, second, torch.where(seen.sum(1) >= min_samples, first,
                                                                         torch.zeros_like(first)))
    return torch.nan_to_num(shift, nan=0.0)
