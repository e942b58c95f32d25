"""MegaPose crops: the crop-box rule, RoI-align resampling and the RGB-D crop.

The crop of a pose hypothesis is centred on the projection of the anchor (object origin) and sized from
the box of the projected mesh points (official ``deepim_crops_robust``/``deepim_boxes``); the detection
box is not used. Resampling reproduces ``torchvision.ops.roi_align(aligned=False, sampling_ratio=4)``
(written here in torch: torchvision does not load beside the CPU torch wheel this project pins).
"""
from __future__ import annotations

import dataclasses

import torch

from .camera import K_crop_resize, boxes_from_uv, project_points

CROP_HW = (240, 320)
CROP_MARGIN = 1.4          # official `lamb`
SAMPLING_RATIO = 4         # roi_align samples per bin and axis
DEPTH_VALID_MIN = 0.99     # crop pixels whose interpolated depth validity is below this get depth 0


def crop_boxes(center_uv: torch.Tensor, boxes: torch.Tensor, image_hw: tuple[int, int],
               margin: float = CROP_MARGIN) -> torch.Tensor:
    """Crop boxes centred at ``center_uv`` that hold ``boxes`` with a margin, at the aspect of the image.

    xdist / ydist = largest distance from the centre to the box edges along x / y; with
    r = max(H, W) / min(H, W) of the input image: width = 2·margin·max(xdist, r·ydist) and
    height = 2·margin·max(xdist / r, ydist). Float, never rounded nor clamped to the image.

    Args:
        center_uv: [B, 2] crop centres (pixels).
        boxes: [B, 4] (x1, y1, x2, y2) boxes to contain.
        image_hw: (H, W) of the input image.

    Returns:
        [B, 4] crop boxes (x1, y1, x2, y2).
    """
    xc, yc = center_uv[:, 0], center_uv[:, 1]
    r = max(image_hw) / min(image_hw)
    xdist = torch.maximum((boxes[:, 0] - xc).abs(), (boxes[:, 2] - xc).abs())
    ydist = torch.maximum((boxes[:, 1] - yc).abs(), (boxes[:, 3] - yc).abs())
    width = torch.maximum(xdist, ydist * r) * 2 * margin
    height = torch.maximum(xdist / r, ydist) * 2 * margin
    return torch.stack((xc - width / 2, yc - height / 2, xc + width / 2, yc + height / 2), dim=-1)


@dataclasses.dataclass
class CropGeometry:
    """Where a pose hypothesis is cropped from the image.

    Attributes:
        boxes_rend: [B, 4] box of the projected mesh points.
        boxes_crop: [B, 4] crop boxes in image pixels (float).
        center_uv: [B, 2] projection of the anchor.
        K_crop: [B, 3, 3] intrinsics of the resampled crop.
    """

    boxes_rend: torch.Tensor
    boxes_crop: torch.Tensor
    center_uv: torch.Tensor
    K_crop: torch.Tensor


def crop_geometry(K: torch.Tensor, TCO: torch.Tensor, points: torch.Tensor, image_hw: tuple[int, int],
                  tCR: torch.Tensor | None = None, crop_hw: tuple[int, int] = CROP_HW,
                  margin: float = CROP_MARGIN) -> CropGeometry:
    """Crop boxes and crop intrinsics of pose hypotheses (official ``PosePredictor.crop_inputs`` geometry).

    Args:
        K: [B, 3, 3] image intrinsics.
        TCO: [B, 4, 4] hypotheses.
        points: [B, N, 3] mesh points (the 2000 official samples; 200 for the extra refiner views).
        image_hw: (H, W) of the image the crop is taken from.
        tCR: [B, 3] anchor in the camera frame; defaults to the object origin (TCO translation).

    Returns:
        :class:`CropGeometry`.
    """
    uv = project_points(points, K, TCO)
    boxes_rend = boxes_from_uv(uv)
    TCR = TCO.clone()
    if tCR is not None:
        TCR[:, :3, 3] = tCR
    center_uv = project_points(torch.zeros_like(points[:, :1]), K, TCR)[:, 0]
    boxes_crop = crop_boxes(center_uv, boxes_rend, image_hw, margin)
    return CropGeometry(boxes_rend, boxes_crop, center_uv, K_crop_resize(K, boxes_crop, crop_hw))


def _roi_axis_samples(start: torch.Tensor, end: torch.Tensor, n_out: int, size: int,
                      sampling_ratio: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-axis roi_align taps: indices and weights [B, n_out, s] of the two pixels each sample reads.

    Sample k of output bin i sits at start + (i + (k + 0.5)/s)·bin, bin = max(end − start, 1) / n_out.
    A sample outside [−1, size] contributes 0; inside, it is clamped to [0, size − 1] and linearly
    interpolated; the bin value is the mean of its s samples (roi_align with aligned=False).

    Returns:
        (low, high, w_low, w_high), indices long and weights float64, each [B, n_out, s].
    """
    start = start.double()
    length = (end.double() - start).clamp_min(1.0)
    bin_size = length / n_out                                            # [B]
    offsets = (torch.arange(n_out, dtype=torch.float64)[:, None]
               + (torch.arange(sampling_ratio, dtype=torch.float64)[None, :] + 0.5) / sampling_ratio)
    pos = start[:, None, None] + offsets[None] * bin_size[:, None, None]  # [B, n_out, s]
    valid = ((pos >= -1.0) & (pos <= size)).double()
    pos = pos.clamp_min(0.0)
    low = pos.floor().long()
    at_end = low >= size - 1
    low = torch.where(at_end, torch.full_like(low, size - 1), low)
    pos = torch.where(at_end, low.double(), pos)
    high = torch.where(at_end, low, low + 1)
    frac = pos - low
    return low, high, (1 - frac) * valid / sampling_ratio, frac * valid / sampling_ratio


def _band_matrix(taps: tuple[torch.Tensor, ...], band_start: int, band_len: int, dtype: torch.dtype
                 ) -> torch.Tensor:
    """Dense [b, n_out, band_len] resampling matrix over pixels band_start … band_start + band_len − 1."""
    low, high, w_low, w_high = taps
    b, n_out, _ = low.shape
    W = torch.zeros(b, n_out, band_len, dtype=torch.float64)
    W.scatter_add_(2, (low - band_start).clamp(0, band_len - 1), w_low)
    W.scatter_add_(2, (high - band_start).clamp(0, band_len - 1), w_high)
    return W.to(dtype)


def _band(taps: tuple[torch.Tensor, ...]) -> tuple[int, int] | None:
    """Smallest pixel range [first, last + 1) that the non-zero taps read, None if there is none."""
    low, high, w_low, w_high = taps
    used = torch.cat((low[w_low > 0], high[w_high > 0]))
    if used.numel() == 0:
        return None
    return int(used.min()), int(used.max()) + 1


def roi_align(images: torch.Tensor, boxes: torch.Tensor, output_hw: tuple[int, int] = CROP_HW,
              image_ids: torch.Tensor | None = None, sampling_ratio: int = SAMPLING_RATIO,
              chunk_size: int = 32) -> torch.Tensor:
    """Bilinear RoI crops with the numbers of ``torchvision.ops.roi_align(aligned=False, spatial_scale=1)``.

    roi_align's 2-D sample grid is separable (each sample's bilinear weight and its validity factor into
    an x part and a y part), so a crop is ``Wy @ image @ Wx^T``; only the band of image rows and columns
    that a chunk of boxes reads takes part in the products.

    Args:
        images: [N, C, H, W] float images.
        boxes: [B, 4] (x1, y1, x2, y2) in image pixels.
        output_hw: (h, w) of the crops.
        image_ids: [B] index into ``images`` of each box (default: box b crops image b, or image 0 if N == 1).
        chunk_size: boxes per product (bounds the temporary memory to chunk_size × C × h × W floats).

    Returns:
        [B, C, h, w] crops, dtype of ``images``.
    """
    N, C, H, W = images.shape
    B = boxes.shape[0]
    out_h, out_w = output_hw
    if image_ids is None:
        image_ids = torch.zeros(B, dtype=torch.long) if N == 1 else torch.arange(B)
    image_ids = image_ids.cpu()
    out = images.new_zeros((B, C, out_h, out_w))
    if B == 0:
        return out
    boxes = boxes.detach().cpu()
    taps_y = _roi_axis_samples(boxes[:, 1], boxes[:, 3], out_h, H, sampling_ratio)
    taps_x = _roi_axis_samples(boxes[:, 0], boxes[:, 2], out_w, W, sampling_ratio)
    order = torch.argsort(image_ids, stable=True)
    for i in range(0, B, chunk_size):
        sel = order[i:i + chunk_size]
        for img_id in torch.unique(image_ids[sel]).tolist():
            part = sel[image_ids[sel] == img_id]
            ty = tuple(t[part] for t in taps_y)
            tx = tuple(t[part] for t in taps_x)
            rows, cols = _band(ty), _band(tx)
            if rows is None or cols is None:
                continue  # every sample falls outside the image: these crops stay 0
            wy = _band_matrix(ty, rows[0], rows[1] - rows[0], images.dtype).to(images.device)  # [b, h, hb]
            wx = _band_matrix(tx, cols[0], cols[1] - cols[0], images.dtype).to(images.device)  # [b, w, wb]
            patch = images[img_id, :, rows[0]:rows[1], cols[0]:cols[1]]                         # [C, hb, wb]
            hb, wb = patch.shape[1:]
            # One GEMM for the rows of every box and channel, then one batched GEMM for the columns.
            tmp = wy.reshape(-1, hb) @ patch.permute(1, 0, 2).reshape(hb, C * wb)              # [b*h, C*wb]
            tmp = tmp.reshape(len(part), out_h * C, wb) @ wx.transpose(1, 2)                   # [b, h*C, w]
            out[part.to(images.device)] = tmp.reshape(len(part), out_h, C, out_w).permute(0, 2, 1, 3)
    return out


def crop_rgbd(images: torch.Tensor, boxes: torch.Tensor, output_hw: tuple[int, int] = CROP_HW,
              image_ids: torch.Tensor | None = None) -> torch.Tensor:
    """Crop RGB or RGB-D images (official ``crop_images``).

    RGB-D: the 4 channels are resampled together, then depth pixels whose resampled validity
    (depth > 0) is below 0.99 are set to 0, so that no interpolated depth mixes with missing depth.

    Args:
        images: [N, 3 or 4, H, W] (RGB in [0, 1], depth in metres as channel 3).
        boxes: [B, 4].

    Returns:
        [B, 3 or 4, h, w].
    """
    C = images.shape[1]
    if C not in (3, 4):
        raise ValueError(f"crop_rgbd takes RGB or RGB-D images [N, 3|4, H, W], got {C} channels")
    if C == 3:
        return roi_align(images, boxes, output_hw, image_ids)
    valid = (images[:, 3:4] > 0).to(images.dtype)
    crops = roi_align(torch.cat((images, valid), dim=1), boxes, output_hw, image_ids)
    depth = crops[:, 3:4] * (crops[:, 4:5] >= DEPTH_VALID_MIN)
    return torch.cat((crops[:, :3], depth), dim=1)
