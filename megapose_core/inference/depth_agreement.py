"""How well a rendered object surface agrees with an observed depth image: the score of the training-free
``geometric`` model, and the depth shift that puts a hypothesis at the observed depth.

A rendered surface sample (pixel or point) at depth ``z`` whose observed depth at the same pixel is ``o``:

* ``|o − z| < τ``: **agrees** — counts for, with weight ``1 − (|o − z| / τ)²``;
* ``o > z + τ``: the rendering lies in front of space the sensor saw as **free** — counts against;
* ``o < z − τ``: something observed is **in front** of it (occlusion) — counts neither way;
* ``o`` missing (0): counts neither way.

``agreement = Σ weights / (n_agree + n_free)`` in [0, 1] (0 when fewer than ``min_samples`` samples agree or
conflict). The samples that are not occluded form the *visible silhouette*; the IoU of its box with the
detection box is the second factor of a full estimate's score.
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


def masked_boxes(mask: torch.Tensor, u: torch.Tensor, v: torch.Tensor,
                 half_pixel: torch.Tensor | float = 0.5) -> torch.Tensor:
    """[B, 4] (x1, y1, x2, y2) box, in pixel-edge coordinates, of the true samples of ``mask`` [B, N] at
    pixel-centre coordinates u, v ([N] or [B, N]) of samples that each cover ± ``half_pixel`` (a float or
    (x, y); 0.5 for image pixels: x1 = min u, x2 = max u + 1, as BOP boxes). An empty mask gives zeros."""
    u = u.expand_as(mask).to(torch.float32)
    v = v.expand_as(mask).to(torch.float32)
    big = torch.finfo(torch.float32).max
    x1 = torch.where(mask, u, big).amin(1)
    y1 = torch.where(mask, v, big).amin(1)
    x2 = torch.where(mask, u, -big).amax(1)
    y2 = torch.where(mask, v, -big).amax(1)
    return _box_from_extremes(x1, y1, x2, y2, mask.any(1), half_pixel)


def grid_masked_boxes(mask: torch.Tensor, u: torch.Tensor, v: torch.Tensor,
                      half_pixel: torch.Tensor | float = 0.5) -> torch.Tensor:
    """:func:`masked_boxes` of masks on a pixel grid: ``mask`` [B, h, w], u [w] and v [h] the (increasing)
    pixel-centre coordinates of the grid's columns and rows. Reads only row and column occupancy."""
    cols, rows = mask.any(1), mask.any(2)                                 # [B, w], [B, h]
    w, h = cols.shape[1], rows.shape[1]
    j = torch.arange(w)
    i = torch.arange(h)
    j1 = torch.where(cols, j, w).amin(1).clamp_max(w - 1)
    j2 = torch.where(cols, j, -1).amax(1).clamp_min(0)
    i1 = torch.where(rows, i, h).amin(1).clamp_max(h - 1)
    i2 = torch.where(rows, i, -1).amax(1).clamp_min(0)
    u, v = u.to(torch.float32), v.to(torch.float32)
    return _box_from_extremes(u[j1], v[i1], u[j2], v[i2], cols.any(1), half_pixel)


def _box_from_extremes(x1, y1, x2, y2, nonempty, half_pixel) -> torch.Tensor:
    if torch.is_tensor(half_pixel) and half_pixel.numel() == 2:
        hx, hy = float(half_pixel[0]), float(half_pixel[1])
    else:
        hx = hy = float(half_pixel)
    boxes = torch.stack((x1 - hx + 0.5, y1 - hy + 0.5, x2 + hx + 0.5, y2 + hy + 0.5), -1)
    return torch.where(nonempty[:, None], boxes, torch.zeros_like(boxes))


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU [B] of boxes a [B, 4] and b [B, 4] or [4] (x1, y1, x2, y2); 0 for empty boxes."""
    b = b.expand_as(a)
    iw = (torch.minimum(a[:, 2], b[:, 2]) - torch.maximum(a[:, 0], b[:, 0])).clamp_min(0)
    ih = (torch.minimum(a[:, 3], b[:, 3]) - torch.maximum(a[:, 1], b[:, 1])).clamp_min(0)
    inter = iw * ih
    area = lambda x: (x[:, 2] - x[:, 0]).clamp_min(0) * (x[:, 3] - x[:, 1]).clamp_min(0)  # noqa: E731
    union = area(a) + area(b) - inter
    return torch.where(union > 0, inter / union.clamp_min(1e-12), torch.zeros_like(inter))
