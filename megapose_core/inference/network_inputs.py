"""Render-and-compare network inputs: the crop of the observation beside renders of the hypothesis.

Official facts (spec §3.4, §4.1 step 4, §4.3; golden ``refiner_iteration.npz``):

* the pose is re-orthonormalised (``normalize_T``) and the anchor is the object origin (tCR = t_CO);
* the observation (RGB in [0, 1], optional depth in metres) is cropped from the projection of the
  current pose, never from the detection box (2000 mesh points);
* the coarse model renders 1 view (the hypothesis itself); refiners render ``TCO+front_3views``
  (4 views, each with its own crop intrinsics from 200 points, view 0 using the 2000-point K_crop);
* per view the channels are [R, G, B, Nr, Ng, Nb, (D)], stacked view-major after the observation;
* depth (observed and rendered) is normalised by the anchor depth z_ref = tCR_z.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import torch

from ..geometry.crops import CROP_HW, crop_geometry, crop_rgbd
from ..geometry.transforms import normalize_T
from ..meshes import MeshDatabase
from ..views import make_multiview_poses, multiview_crop_intrinsics

DEPTH_NORMALIZATIONS = ("tCR_scale", "tCR_scale_clamp_center", "tCR_center_clamp", "none")


@dataclasses.dataclass(frozen=True)
class InputLayout:
    """What a network sees, from its training configuration.

    Attributes:
        n_views: rendered views (1: coarse, the hypothesis; 4: ``TCO+front_3views`` refiners).
        render_normals: add the normals render (3 channels) to each view.
        render_depth: add the rendered depth (1 channel) to each view.
        input_depth: add the observed depth as channel 3 of the observation.
        depth_normalization: one of :data:`DEPTH_NORMALIZATIONS`.
        crop_hw: (H, W) of the crops and renders (official 240 x 320; the run's ``render_size``).
    """

    n_views: int = 1
    render_normals: bool = True
    render_depth: bool = False
    input_depth: bool = False
    depth_normalization: str = "tCR_scale"
    crop_hw: tuple[int, int] = CROP_HW

    def __post_init__(self):
        if self.n_views not in (1, 4):
            raise ValueError(f"n_views must be 1 (coarse) or 4 (TCO+front_3views refiner), got {self.n_views}")
        if self.depth_normalization not in DEPTH_NORMALIZATIONS:
            raise ValueError(f"unknown depth normalization {self.depth_normalization!r}: {DEPTH_NORMALIZATIONS}")

    @property
    def channels_per_view(self) -> int:
        return 3 + 3 * self.render_normals + self.render_depth

    @property
    def n_channels(self) -> int:
        """Network input channels: (3 + [1]) + n_views × (3 + [3] + [1])."""
        return 3 + self.input_depth + self.n_views * self.channels_per_view


COARSE_LAYOUT = InputLayout(n_views=1)                                    # 9 channels
REFINER_RGB_LAYOUT = InputLayout(n_views=4)                               # 27 channels
REFINER_RGBD_LAYOUT = InputLayout(n_views=4, render_depth=True, input_depth=True,
                                  depth_normalization="tCR_scale_clamp_center")  # 32 channels


def normalize_depth(depth: torch.Tensor, z_ref: torch.Tensor, mode: str) -> torch.Tensor:
    """Official ``normalize_depth``: depth [B, ..., H, W] metres, z_ref [B] → same shape as depth.

    ``tCR_scale``: d / z; ``tCR_scale_clamp_center``: clamp(d / z, 0, 2) − 1 (missing depth → −1);
    ``tCR_center_clamp``: clamp(d − z, −2, 2); ``none``: d.
    """
    z = z_ref.reshape((-1,) + (1,) * (depth.ndim - 1))
    if mode == "tCR_scale":
        return depth / z
    if mode == "tCR_scale_clamp_center":
        return (depth / z).clamp(0, 2) - 1
    if mode == "tCR_center_clamp":
        return (depth - z).clamp(-2, 2)
    if mode == "none":
        return depth
    raise ValueError(f"unknown depth normalization {mode!r}: {DEPTH_NORMALIZATIONS}")


@dataclasses.dataclass
class NetworkInputs:
    """One render-and-compare batch.

    Attributes:
        x: [B, C, h, w] network input (h, w = ``layout.crop_hw``, official 240 x 320) = cat(images_crop, renders), in the dtype / memory format asked.
        images_crop: [B, 3 or 4, h, w] float32 observation crop (depth normalised when present).
        renders: [B, V × (3 | 6 | 7), h, w] the render channels of ``x`` (a view of it).
        TCO: [B, 4, 4] normalised input poses; tCR: [B, 3] anchors.
        K_crop: [B, 3, 3] crop intrinsics of view 0 (the pose update uses them).
        KV_crop: [B, V, 3, 3]; TCV_O: [B, V, 4, 4]; boxes_rend, boxes_crop: [B, 4].
    """

    x: torch.Tensor
    images_crop: torch.Tensor
    renders: torch.Tensor
    TCO: torch.Tensor
    tCR: torch.Tensor
    K_crop: torch.Tensor
    KV_crop: torch.Tensor
    TCV_O: torch.Tensor
    boxes_rend: torch.Tensor
    boxes_crop: torch.Tensor


def build_network_inputs(images: torch.Tensor, K: torch.Tensor, TCO: torch.Tensor, labels: Sequence[str],
                         mesh_db: MeshDatabase, renderer, layout: InputLayout,
                         image_ids: torch.Tensor | None = None, x_dtype: torch.dtype = torch.float32, channels_last: bool = False) -> NetworkInputs:
    """Assemble the input of a coarse or refiner network for B pose hypotheses.

    Args:
        images: [N, 3 or 4, H, W] observations (RGB in [0, 1], depth in metres as channel 3).
        K: [B, 3, 3] intrinsics of the image of each hypothesis.
        TCO: [B, 4, 4] hypotheses (normalised here).
        labels: B object labels.
        mesh_db: the mesh database (its 2000 / 200 official point samples).
        renderer: a :class:`megapose_core.rendering.Renderer` over the same meshes.
        layout: :class:`InputLayout` of the network.
        image_ids: [B] index into ``images`` (default: one image, or image b for hypothesis b).
        The crops and renders are ``layout.crop_hw`` (h, w).
        x_dtype, channels_last: dtype and memory format of ``x`` (the network's, e.g. bfloat16 NHWC on
            CPU), so that the parts are written into it once, converting on the way, with no cast later.

    Returns:
        :class:`NetworkInputs`.
    """
    B = TCO.shape[0]
    if len(labels) != B or K.shape != (B, 3, 3):
        raise ValueError(f"labels ({len(labels)}) and K {tuple(K.shape)} must match the {B} poses")
    if layout.input_depth and images.shape[1] != 4:
        raise ValueError("this network needs depth: images must be [N, 4, H, W] (RGB + depth in metres)")
    image_hw = tuple(images.shape[-2:])
    crop_hw = tuple(layout.crop_hw)
    TCO = normalize_T(TCO)
    tCR = TCO[:, :3, 3].clone()
    geo = crop_geometry(K, TCO, mesh_db.sample_points(labels, 2000), image_hw, tCR=tCR, crop_hw=crop_hw)
    observed = images if layout.input_depth else images[:, :3]
    images_crop = crop_rgbd(observed, geo.boxes_crop, crop_hw, image_ids)

    if layout.n_views == 1:
        TCV_O = TCO[:, None]
        KV_crop = geo.K_crop[:, None]
    else:
        TCV_O = make_multiview_poses(TCO, tCR)
        KV_crop = multiview_crop_intrinsics(K, TCV_O, mesh_db.sample_points(labels, 200), geo.K_crop,
                                            image_hw, crop_hw)
    V = layout.n_views
    labels_mv = [label for label in labels for _ in range(V)]
    outputs = ("rgb",) + (("normals",) if layout.render_normals else ()) + (("depth",) if layout.render_depth else ())
    # One output tensor; the renderer writes RGB and normals straight into its channels when they form
    # a [B·V, 3, h, w] view (one object, or one view), else each part is copied in (one conversion).
    n_obs = images_crop.shape[1]
    x = torch.empty((B, n_obs + V * layout.channels_per_view, *crop_hw), dtype=x_dtype, device=images_crop.device,
                    memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    views = x[:, n_obs:].unflatten(1, (V, layout.channels_per_view))          # [B, V, c, h, w] view of x
    direct = {}
    if B == 1 or V == 1:
        flat = views[0] if B == 1 else views[:, 0]                           # [B·V, c, h, w] view of x
        direct["rgb"] = flat[:, 0:3]
        if layout.render_normals:
            direct["normals"] = flat[:, 3:6]
    rendered = renderer.render(labels_mv, TCV_O.reshape(B * V, 4, 4), KV_crop.reshape(B * V, 3, 3),
                               resolution=crop_hw, outputs=outputs, out=direct)
    if "rgb" not in direct:
        views[:, :, 0:3].copy_(rendered.rgb.unflatten(0, (B, V)))
        if layout.render_normals:
            views[:, :, 3:6].copy_(rendered.normals.unflatten(0, (B, V)))
    if layout.render_depth:
        c = 6 if layout.render_normals else 3
        depth = normalize_depth(rendered.depth, tCR[:, 2].repeat_interleave(V), layout.depth_normalization)
        views[:, :, c:c + 1].copy_(depth.unflatten(0, (B, V)))
    if layout.input_depth:
        images_crop = torch.cat((images_crop[:, :3], normalize_depth(images_crop[:, 3:4], tCR[:, 2],
                                                                     layout.depth_normalization)), dim=1)
    x[:, :n_obs].copy_(images_crop)
    renders = x[:, n_obs:]
    return NetworkInputs(x=x, images_crop=images_crop, renders=renders, TCO=TCO, tCR=tCR, K_crop=geo.K_crop,
                         KV_crop=KV_crop, TCV_O=TCV_O, boxes_rend=geo.boxes_rend, boxes_crop=geo.boxes_crop)
