"""Training losses: the refiner's disentangled point-matching loss and the coarse model's BCE.

Official facts (M ``lib3d/cosypose_ops.py``: ``loss_refiner_CO_disentangled_reference_point``,
``loss_CO_symmetric``; M ``training/megapose_forward_loss.py``; paper appendix "Refiner loss"):

* the targets of one refiner iteration are computed from the first "possible GT" (identity symmetry)
  TCO* and the iteration's input pose TCO^k (normalised), crop intrinsics K_crop (fx, fy of view 0)
  and anchor tCR: dR* = R* R^kᵀ, tCR'* = t* − dR*(t^k − tCR), vz* = z(tCR'*) / z(tCR),
  (vx*, vy*) = (fx, fy)·(xy(tCR'*) / z(tCR'*) − xy(tCR) / z(tCR));
* three poses, each with one predicted part and the others at their targets, keep only the part
  they test: the rotation of F(TCO^k, [vx*, vy*, vz*], dR), the x-y translation of
  F(TCO^k, [vx, vy, vz*], dR*), the depth of F(TCO^k, [vx*, vy*, vz], dR*); every other entry of
  each is TCO*'s;
* each is compared with every possible GT (TCO* · S for the object's symmetries S, identity first),
  distance = mean over points and coordinates of |T x − T* x| (L1, ``.flatten(-2, -1).mean(-1)``),
  minimum over the symmetries; the loss is the sum of the three terms, averaged over the batch and
  the iterations (``loss_hypotheses.mean()``);
* coarse: ``BCEWithLogitsLoss`` on the logits (temperature 1) against 1 (positive) / 0 (negative),
  averaged over hypotheses and batch.

Gradients flow into the network outputs only (inputs, targets and points are constants), as
officially: poses are detached between iterations.
"""
from __future__ import annotations

from typing import Dict, Tuple

import torch
import torch.nn.functional as F

from ..geometry.rotations import ortho6d_to_rotmat, rotmat_to_ortho6d
from ..geometry.transforms import pose_update_with_reference_point, transform_points


def pose_distance_symmetric(TCO_possible_gt: torch.Tensor, TCO_pred: torch.Tensor, points: torch.Tensor
                            ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Official ``loss_CO_symmetric`` with L1: min over symmetries of the mean |T x − T* x|.

    Args:
        TCO_possible_gt: [B, S, 4, 4] GT poses composed with each symmetry (identity first).
        TCO_pred: [B, 4, 4].
        points: [B, N, 3] object points (metres).

    Returns:
        distances [B] (metres, mean over N points × 3 coordinates) and the argmin symmetry ids [B].
    """
    B, S = TCO_possible_gt.shape[:2]
    assert TCO_possible_gt.shape[-2:] == (4, 4) and TCO_pred.shape == (B, 4, 4)
    assert points.dim() == 3 and points.shape[0] == B and points.shape[-1] == 3
    N = points.shape[1]
    gt_points = transform_points(TCO_possible_gt.reshape(B * S, 4, 4),
                                 points.repeat_interleave(S, 0)).reshape(B, S, N, 3)
    pred_points = transform_points(TCO_pred, points)
    dist = (pred_points[:, None] - gt_points).abs().flatten(-2, -1).mean(-1)   # [B, S]
    best, idx = dist.min(dim=1)
    return best, idx


def refiner_targets(TCO_gt: torch.Tensor, TCO_input: torch.Tensor, K_crop: torch.Tensor, tCR: torch.Tensor
                    ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact network outputs that map TCO_input onto TCO_gt with the official pose update.

    Returns:
        dR* [B, 3, 3], vxvy* [B, 2], vz* [B, 1].
    """
    dR = TCO_gt[:, :3, :3] @ TCO_input[:, :3, :3].transpose(-1, -2)
    tCR_out = TCO_gt[:, :3, 3] - (dR @ (TCO_input[:, :3, 3] - tCR)[..., None])[..., 0]
    vz = tCR_out[:, 2:3] / tCR[:, 2:3]
    fxfy = torch.stack((K_crop[:, 0, 0], K_crop[:, 1, 1]), dim=-1)
    vxvy = fxfy * (tCR_out[:, :2] / tCR_out[:, 2:3] - tCR[:, :2] / tCR[:, 2:3])
    return dR, vxvy, vz


def refiner_target_outputs(TCO_gt: torch.Tensor, TCO_input: torch.Tensor, K_crop: torch.Tensor,
                           tCR: torch.Tensor) -> torch.Tensor:
    """[B, 9] refiner output (6D rotation, vx, vy, vz) that gives exactly TCO_gt (zero loss)."""
    dR, vxvy, vz = refiner_targets(TCO_gt, TCO_input, K_crop, tCR)
    return torch.cat((rotmat_to_ortho6d(dR), vxvy, vz), dim=-1)


def refiner_loss(TCO_possible_gt: torch.Tensor, TCO_input: torch.Tensor, refiner_outputs: torch.Tensor,
                 K_crop: torch.Tensor, points: torch.Tensor, tCR: torch.Tensor
                 ) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """The disentangled reference-point loss of one refiner iteration (official formulation).

    Args:
        TCO_possible_gt: [B, S, 4, 4] (index 0 = the GT itself).
        TCO_input: [B, 4, 4] the iteration's (normalised) input poses.
        refiner_outputs: [B, 9] network outputs (float32: cast before calling under autocast).
        K_crop: [B, 3, 3] crop intrinsics of view 0; points: [B, N, 3]; tCR: [B, 3] anchors.

    Returns:
        loss [B] = loss_orn + loss_xy + loss_z, and {"loss_orn", "loss_xy", "loss_z"} ([B] each).
    """
    B = TCO_input.shape[0]
    assert refiner_outputs.shape == (B, 9), f"refiner outputs must be [B, 9], got {tuple(refiner_outputs.shape)}"
    assert K_crop.shape == (B, 3, 3) and tCR.shape == (B, 3) and TCO_possible_gt.dim() == 4
    TCO_gt = TCO_possible_gt[:, 0]
    dR = ortho6d_to_rotmat(refiner_outputs[:, 0:6])
    vxvy, vz = refiner_outputs[:, 6:8], refiner_outputs[:, 8:9]
    with torch.no_grad():
        dR_gt, vxvy_gt, vz_gt = refiner_targets(TCO_gt, TCO_input, K_crop, tCR)

    def update(vxvy_, vz_, dR_):
        return pose_update_with_reference_point(TCO_input, K_crop, torch.cat((vxvy_, vz_), dim=-1), dR_, tCR)

    # Each term keeps one part of its update and takes the rest from the GT (official construction).
    R_pred = update(vxvy_gt, vz_gt, dR)[:, :3, :3]
    T_orn = torch.cat((torch.cat((R_pred, TCO_gt[:, :3, 3:]), dim=-1), TCO_gt[:, 3:]), dim=-2)
    xy_pred = update(vxvy, vz_gt, dR_gt)[:, :2, 3]
    t_xy = torch.cat((xy_pred, TCO_gt[:, 2:3, 3]), dim=-1)
    T_xy = _with_translation(TCO_gt, t_xy)
    z_pred = update(vxvy_gt, vz, dR_gt)[:, 2:3, 3]
    t_z = torch.cat((TCO_gt[:, :2, 3], z_pred), dim=-1)
    T_z = _with_translation(TCO_gt, t_z)

    loss_orn, _ = pose_distance_symmetric(TCO_possible_gt, T_orn, points)
    loss_xy, _ = pose_distance_symmetric(TCO_possible_gt, T_xy, points)
    loss_z, _ = pose_distance_symmetric(TCO_possible_gt, T_z, points)
    return loss_orn + loss_xy + loss_z, {"loss_orn": loss_orn, "loss_xy": loss_xy, "loss_z": loss_z}


def _with_translation(T: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    top = torch.cat((T[:, :3, :3], t[..., None]), dim=-1)
    return torch.cat((top, T[:, 3:]), dim=-2)


def coarse_loss(logits: torch.Tensor, labels: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """Official coarse loss: BCE with logits / temperature, per hypothesis ([B] or [B, n] → same shape)."""
    return F.binary_cross_entropy_with_logits(logits.float() / temperature, labels.float(), reduction="none")


def pose_errors(TCO_pred: torch.Tensor, TCO_gt: torch.Tensor) -> Dict[str, torch.Tensor]:
    """Diagnostics [B]: rotation error (degrees), translation error (metres), |Δz| (metres)."""
    Rrel = TCO_pred[:, :3, :3].transpose(-1, -2) @ TCO_gt[:, :3, :3]
    cos = ((Rrel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return {"err_rot_deg": torch.rad2deg(torch.arccos(cos)),
            "err_trans_m": (TCO_pred[:, :3, 3] - TCO_gt[:, :3, 3]).norm(dim=-1),
            "err_z_m": (TCO_pred[:, 2, 3] - TCO_gt[:, 2, 3]).abs()}
