"""Training pose hypotheses: the refiner's perturbed GT poses and the coarse model's 1-vs-many views.

Official facts (M = megapose6d ``src/megapose``; H = happypose, same content):

* perturbation (M ``lib3d/transform_ops.py:add_noise``, used by ``training/megapose_forward_loss.py``
  for both recipes): Euler angles (static x-y-z, ``transforms3d.euler.euler2mat``, i.e.
  R = Rz(c)·Ry(b)·Rx(a)) drawn from N(0, σ_deg) per axis, applied on the right of the rotation
  (R' = R·R_noise, a rotation in the object frame); translation noise N(0, σ_t) added to t (metres).
  ``TrainingConfig`` defaults, not overridden by the released recipes (M
  ``scripts/run_megapose_training.py``): σ_deg = (15, 15, 15), σ_t = (0.01, 0.01, 0.05) m.
  The paper (appendix "Pose hypotheses in the coarse model", §"Refiner model") writes
  σ_t = (0.02, 0.02, 0.05) "centimeters" (a typo for metres); the code's 0.01 m is the default here.
* coarse candidates (M ``lib3d/multiview.py``: ``make_TCO_multiview(multiview_type="sphere_26views",
  remove_TCO_rendering=True, views_inplane_rotations=True)``): a helper camera at the input camera's
  centre looks at the anchor (object origin) with the input camera's up vector; 26 cameras sit at
  offsets ``r·(x, y, z)`` in that helper's (right, forward, up) axes, for y in (0, 1, 2), x in
  (0, −1, 1), z in (0, 1, −1) without (0, 1, 0) (the anchor itself), r = |anchor|, each looking at
  the anchor with the same up vector; each view gets in-plane rotations Rz(0°, 90°, 180°, 270°) on
  the left of its rotation; 104 candidates, view-major, candidate 0 (the helper itself, no in-plane
  rotation) is the positive.
* positives / negatives (M ``megapose_forward_loss.py``, ``hypotheses_init_method=
  "coarse_classif_multiview_paper"``, ``n_hypotheses=6``): per sample 6 candidates drawn without
  replacement; if candidate 0 is not among them, with probability 0.7 (``np.random.rand() > 0.3``)
  hypothesis slot 0 is replaced by candidate 0 (``randint(n_rendered_views=1)`` is always 0).
  Label 1 for candidate 0, 0 otherwise.

Documented deviation (``placement="object"``, the default): the public code uses the object pose
*in the view camera*, T_VO, directly as the hypothesis in the input camera, which puts every
hypothesis (the positive too) on the optical axis, so its observation crop is taken around the
principal point rather than around the object. At inference the hypotheses sit on the object
(auto-depth from the detection box) and the crop follows them. Here the same relative viewpoint is
expressed at the object's position: R_hyp = R_C0V0 · Rz(θ) · R_VO and t_hyp = t' (the perturbed
translation), so the positive is exactly the refiner's perturbed pose T' (as the paper describes)
and every negative is the object seen from another cube camera, in place. ``placement=
"principal_point"`` reproduces the public code (T_VO as is).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from ..geometry.transforms import invert_T, make_T

DEFAULT_EULER_DEG_STD = (15.0, 15.0, 15.0)
DEFAULT_TRANS_STD = (0.01, 0.01, 0.05)
N_COARSE_HYPOTHESES = 6
P_FORCE_POSITIVE = 0.7
INPLANE_ANGLES = (0.0, math.pi / 2, math.pi, 3 * math.pi / 2)
PLACEMENTS = ("object", "principal_point")


def euler_xyz_to_rotmat(angles: torch.Tensor) -> torch.Tensor:
    """Static-axes x-y-z Euler angles (radians, [..., 3]) → R = Rz(c)·Ry(b)·Rx(a) ([..., 3, 3])."""
    a, b, c = angles.unbind(-1)
    ca, sa, cb, sb, cc, sc = torch.cos(a), torch.sin(a), torch.cos(b), torch.sin(b), torch.cos(c), torch.sin(c)
    rows = (
        cb * cc, sa * sb * cc - ca * sc, ca * sb * cc + sa * sc,
        cb * sc, sa * sb * sc + ca * cc, ca * sb * sc - sa * cc,
        -sb, sa * cb, ca * cb,
    )
    return torch.stack(rows, dim=-1).reshape(angles.shape[:-1] + (3, 3))


def rotation_about_z(angle: float, dtype=torch.float64) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


def perturb_poses(TCO: torch.Tensor, rng: np.random.Generator,
                  euler_deg_std: Sequence[float] = DEFAULT_EULER_DEG_STD,
                  trans_std: Sequence[float] = DEFAULT_TRANS_STD) -> torch.Tensor:
    """The official ``add_noise``: R' = R·R(euler ~ N(0, σ_deg)), t' = t + N(0, σ_t).

    Args:
        TCO: [B, 4, 4] ground-truth poses (metres).
        rng: numpy generator (the draws: B×3 Euler angles, then B×3 translations).

    Returns:
        [B, 4, 4] perturbed poses (same dtype / device).
    """
    B = TCO.shape[0]
    euler = rng.normal(0.0, 1.0, size=(B, 3)) * np.asarray(euler_deg_std, dtype=np.float64)
    trans = rng.normal(0.0, 1.0, size=(B, 3)) * np.asarray(trans_std, dtype=np.float64)
    R_noise = euler_xyz_to_rotmat(torch.from_numpy(np.deg2rad(euler))).to(TCO)
    out = TCO.clone()
    out[:, :3, :3] = TCO[:, :3, :3] @ R_noise
    out[:, :3, 3] = TCO[:, :3, 3] + torch.from_numpy(trans).to(TCO)
    return out


def sphere_26_offsets() -> list[tuple[float, float, float]]:
    """The 26 cube-camera offsets in the helper camera's (right, forward, up) axes, official order."""
    offsets = []
    for y in (0, 1, 2):
        for x in (0, -1, 1):
            for z in (0, 1, -1):
                if (x, y, z) != (0, 1, 0):
                    offsets.append((float(x), float(y), float(z)))
    return offsets


def _look_at(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """OpenCV camera rotations (columns right, down, forward) at ``eye`` looking at ``target``.

    Panda3D ``lookAt`` semantics: forward f, right = normalize(f × up), up' = right × f. Where f is
    parallel to ``up`` (measure zero with perturbed poses) the helper camera's forward is used as up.
    """
    forward = target - eye
    forward = forward / forward.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    right = torch.cross(forward, up, dim=-1)
    norm = right.norm(dim=-1, keepdim=True)
    degenerate = norm[..., 0] < 1e-9
    if degenerate.any():
        alt = torch.cross(forward, torch.tensor([0.0, 0.0, 1.0], dtype=forward.dtype).expand_as(forward), dim=-1)
        right = torch.where(degenerate[..., None], alt, right)
        norm = right.norm(dim=-1, keepdim=True)
    right = right / norm.clamp_min(1e-12)
    up_cam = torch.cross(right, forward, dim=-1)
    return torch.stack((right, -up_cam, forward), dim=-1)


def sphere_26_camera_poses(tCR: torch.Tensor) -> torch.Tensor:
    """TC0_CV of the 26 cube cameras (official ``get_26_views_TCO_pos_sphere``), OpenCV axes.

    Args:
        tCR: [B, 3] anchor in camera 0 (metres).

    Returns:
        [B, 26, 4, 4] float64 camera poses in camera 0; index 0 is the helper camera itself.
    """
    B = tCR.shape[0]
    anchor = tCR.double()
    up = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64).expand(B, 3)   # camera-0 up (Panda +z)
    origin = torch.zeros_like(anchor)
    helper = _look_at(origin, anchor, up)   # columns: right, down, forward
    radius = anchor.norm(dim=-1, keepdim=True)
    poses = []
    for right, forward, upward in sphere_26_offsets():
        eye = (helper[:, :, 0] * right + helper[:, :, 2] * forward - helper[:, :, 1] * upward) * radius
        poses.append(make_T(_look_at(eye, anchor, up), eye))
    return torch.stack(poses, dim=1)


def coarse_candidates(TCO: torch.Tensor, placement: str = "object") -> torch.Tensor:
    """The 104 coarse training candidates around (perturbed) poses TCO.

    Args:
        TCO: [B, 4, 4] perturbed GT poses T' (anchor = object origin).
        placement: "object" (default: viewpoints expressed at the object's position, see the module
            doc) or "principal_point" (the public code: T_VO used as the pose in the input camera).

    Returns:
        [B, 104, 4, 4] (dtype of TCO), index = 4·view + in-plane rotation; index 0 is the positive
        (equal to TCO with ``placement="object"``).
    """
    if placement not in PLACEMENTS:
        raise ValueError(f"placement must be one of {PLACEMENTS}, got {placement!r}")
    B = TCO.shape[0]
    T = TCO.double()
    TC0_CV = sphere_26_camera_poses(T[:, :3, 3])                 # [B, 26, 4, 4]
    TCV_O = invert_T(TC0_CV) @ T[:, None]                         # object in each view camera
    Rz = torch.stack([rotation_about_z(a) for a in INPLANE_ANGLES])  # [4, 3, 3]
    R = Rz[None, None] @ TCV_O[:, :, None, :3, :3]                # [B, 26, 4, 3, 3]
    if placement == "principal_point":
        t = TCV_O[:, :, None, :3, 3].expand(B, 26, 4, 3)
    else:
        R = TC0_CV[:, 0, None, None, :3, :3] @ R                  # back into camera 0 at the object
        t = T[:, None, None, :3, 3].expand(B, 26, 4, 3)
    out = make_T(R, t).reshape(B, 26 * len(INPLANE_ANGLES), 4, 4)
    return out.to(TCO.dtype)


def sample_coarse_hypotheses(TCO: torch.Tensor, rng: np.random.Generator,
                             n_hypotheses: int = N_COARSE_HYPOTHESES,
                             p_force_positive: float = P_FORCE_POSITIVE,
                             placement: str = "object") -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """The official 1-vs-many draw of coarse hypotheses from the 104 candidates of each sample.

    Args:
        TCO: [B, 4, 4] perturbed GT poses.
        rng: numpy generator.

    Returns:
        hypotheses [B, n, 4, 4], labels [B, n] float32 (1 = positive), candidate ids [B, n] int64.
    """
    cands = coarse_candidates(TCO, placement)
    B, n_cands = cands.shape[:2]
    if not 1 <= n_hypotheses <= n_cands:
        raise ValueError(f"n_hypotheses must be in [1, {n_cands}], got {n_hypotheses}")
    ids = np.empty((B, n_hypotheses), dtype=np.int64)
    for b in range(B):
        ids[b] = rng.permutation(n_cands)[:n_hypotheses]
        if not (ids[b] == 0).any() and rng.random() < p_force_positive:
            ids[b, 0] = 0
    labels = torch.from_numpy((ids == 0).astype(np.float32))
    hyps = cands[torch.arange(B)[:, None], torch.from_numpy(ids)]
    return hyps, labels, ids
