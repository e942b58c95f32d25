"""Renderer tests on real data: the official renders (golden renders.npz) and LM-O ground truth.

GL drivers differ, so renders are compared by convention and statistics, not bit for bit (golden
README, "Observed behaviour" 1-3).
"""
import json

import cv2
import numpy as np
import pytest
import torch

from megapose_core.meshes import Mesh, MeshDatabase
from megapose_core.rendering import Renderer, RenderOutput
from megapose_core.rendering.draw_order import cache_friendly_order
from megapose_core.rendering.normals_encoding import encode_normals, panda_from_opencv, ramp_texel
from megapose_core.rendering.orientation import orient_closed_mesh

SCENE = "test/000002"
H, W = 240, 320


# ---------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def renders(golden):
    return golden("renders")


@pytest.fixture(scope="module")
def sphere_mesh(renders) -> Mesh:
    n = len(renders["sphere_vertices"])
    return Mesh(label="sphere", path=None, vertices=renders["sphere_vertices"].astype(np.float64),
                faces=renders["sphere_faces"].astype(np.int64),
                vertex_colors=np.tile(renders["sphere_vertex_color"][None], (n, 1)), uv=None, texture=None,
                vertex_normals=renders["sphere_vertex_normals"].astype(np.float64))


@pytest.fixture(scope="module")
def lmo_db(lmo_dir) -> MeshDatabase:
    return MeshDatabase.from_folder(lmo_dir / "models", units="mm")


@pytest.fixture(scope="module")
def renderer(sphere_mesh, lmo_db) -> Renderer:
    r = Renderer(lmo_db)
    r.add_meshes([sphere_mesh])
    yield r
    r.close()


def _u8(images: torch.Tensor) -> np.ndarray:
    """[3, H, W] float in [0, 1] → [H, W, 3] uint8 values (exact: the renderer returns uint8 / 255)."""
    return np.round(images.permute(1, 2, 0).numpy() * 255).astype(np.int64)


def _erode(mask: np.ndarray, pixels: int = 2) -> np.ndarray:
    size = 2 * pixels + 1
    return cv2.erode(mask.astype(np.uint8), np.ones((size, size), np.uint8)).astype(bool)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def _gt_views(lmo_dir, image_id: int):
    """Labels, TCO [N, 4, 4] (metres) and K [N, 3, 3] of the GT instances of one LM-O image, and infos."""
    scene = lmo_dir / SCENE
    gt = json.loads((scene / "scene_gt.json").read_text())[str(image_id)]
    cam = json.loads((scene / "scene_camera.json").read_text())[str(image_id)]
    info = json.loads((scene / "scene_gt_info.json").read_text())[str(image_id)]
    TCO = np.tile(np.eye(4), (len(gt), 1, 1))
    TCO[:, :3, :3] = np.array([o["cam_R_m2c"] for o in gt]).reshape(-1, 3, 3)  # row-major R
    TCO[:, :3, 3] = np.array([o["cam_t_m2c"] for o in gt]) / 1000.0             # mm → m
    K = np.tile(np.array(cam["cam_K"]).reshape(1, 3, 3), (len(gt), 1, 1))
    labels = [f"obj_{o['obj_id']:06d}" for o in gt]
    return labels, torch.from_numpy(TCO), torch.from_numpy(K), info


# ---------------------------------------------------------------------- official sphere renders
def test_sphere_matches_official_conventions(renderer, renders):
    TCO = torch.from_numpy(renders["sphere_TCO"])
    K = torch.from_numpy(np.tile(renders["sphere_K"][None], (len(TCO), 1, 1)))
    out = renderer.render(["sphere"] * len(TCO), TCO, K, resolution=(H, W))
    assert isinstance(out, RenderOutput)
    assert out.rgb.shape == (3, 3, H, W) and out.normals.shape == (3, 3, H, W) and out.depth.shape == (3, 1, H, W)
    assert out.rgb.dtype == out.normals.dtype == out.depth.dtype == torch.float32

    for b in range(len(TCO)):
        mask = out.depth[b, 0].numpy() > 0
        expected_mask = renders["sphere_expected_mask"][b]
        assert _iou(mask, expected_mask) >= 0.98
        both = mask & expected_mask
        interior = _erode(both)
        depth_error = np.abs(out.depth[b, 0].numpy() - renders["sphere_expected_depth"][b])
        assert np.median(depth_error[both]) < 1e-4           # metric z; observed 0.05 mm (facets)
        assert depth_error[interior].max() < 1e-3            # observed 0.18 mm
        rgb = _u8(out.rgb[b])
        assert (rgb[mask] == 128).all() and (rgb[~mask] == 0).all()  # grey 128 exactly, black background
        normals = _u8(out.normals[b])
        assert (normals[~mask] == 0).all()

        # Against the official encoding of the analytic normal, away from the wrap seams.
        n_panda = renders["sphere_expected_normal_panda_eye"][b]
        assert np.allclose(panda_from_opencv(renders["sphere_expected_normal_cv"][b]), n_panda, atol=1e-6)
        frac = n_panda - np.floor(n_panda)
        off_seam = np.minimum(frac, 1 - frac) > 1.5 / 32
        expected = encode_normals(n_panda).astype(np.int64)
        official = renders["sphere_normals"][b].astype(np.int64)
        for c in range(3):
            pixels = interior & off_seam[..., c]
            ours_vs_analytic = np.abs(normals[..., c] - expected[..., c])[pixels]
            assert np.median(ours_vs_analytic) <= 1 and np.percentile(ours_vs_analytic, 99) <= 2
            # Observed against the official llvmpipe render: R and G median 0 (p95 1); B median 2
            # (p95 4) because official llvmpipe took the nearest texel along B (we filter linearly).
            ours_vs_official = np.abs(normals[..., c] - official[..., c])[pixels]
            assert np.median(ours_vs_official) <= (1 if c < 2 else 3)


def test_object_matches_official_render(renderer, renders):
    label = f"obj_{int(renders['obj_id']):06d}"
    out = renderer.render([label], torch.from_numpy(renders["obj_TCO"][None]),
                          torch.from_numpy(renders["obj_K_crop"][None]), resolution=(H, W))
    mask = out.depth[0, 0].numpy() > 0
    assert _iou(mask, renders["obj_mask"]) >= 0.95           # observed 0.992
    interior = _erode(mask & renders["obj_mask"])
    rgb_error = np.abs(_u8(out.rgb[0]) - renders["obj_rgb"].astype(np.int64))[interior]
    assert np.median(rgb_error) == 0 and rgb_error.mean() < 1.0   # observed mean 0.35 levels
    depth_error = np.abs(out.depth[0, 0].numpy() - renders["obj_depth"])[interior]
    assert np.median(depth_error) < 1e-3                      # observed 0.2 mm
    normals_error = np.abs(_u8(out.normals[0]) - renders["obj_normals"].astype(np.int64))[interior]
    assert np.median(normals_error[:, :2]) <= 1 and np.median(normals_error[:, 2]) <= 3


# ---------------------------------------------------------------------- real LM-O images
def test_lmo_image3_silhouettes_and_depth(renderer, lmo_dir):
    labels, TCO, K, info = _gt_views(lmo_dir, 3)
    out = renderer.render(labels, TCO, K, resolution=(480, 640))
    depth = out.depth[:, 0].numpy()
    for i, mask in enumerate(depth > 0):
        ys, xs = np.nonzero(mask)
        # BOP bbox_obj = [x_min, y_min, x_max - x_min, y_max - y_min] of the full silhouette.
        x, y, w, h = info[i]["bbox_obj"]
        assert _box_iou((xs.min(), ys.min(), xs.max(), ys.max()), (x, y, x + w, y + h)) >= 0.9  # observed 1.0

    real = cv2.imread(str(lmo_dir / SCENE / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000
    nearest = np.where(depth > 0, depth, np.inf).min(axis=0)
    nearest[np.isinf(nearest)] = 0
    visible = (nearest > 0) & (real > 0) & (np.abs(nearest - real) < 0.05)
    assert visible.sum() > 10000
    assert np.median(np.abs(nearest - real)[visible]) <= 5e-3  # observed 4.5 mm (Kinect depth vs GT poses)


@pytest.mark.parametrize("image_id", [38, 61, 102, 417, 1169])
def test_lmo_silhouette_boxes(renderer, lmo_dir, image_id):
    # BOP boxes cover the silhouette beyond the image border: render a canvas 200 px larger on each
    # side (principal point shifted by the margin), which also exercises several atlas chunks.
    margin = 200
    labels, TCO, K, info = _gt_views(lmo_dir, image_id)
    K = K.clone()
    K[:, :2, 2] += margin
    masks = renderer.render_depth(labels, TCO, K, (480 + 2 * margin, 640 + 2 * margin))[:, 0].numpy() > 0
    for mask, obj_info in zip(masks, info):
        x, y, w, h = obj_info["bbox_obj"]
        ys, xs = np.nonzero(mask)
        box = (xs.min() - margin, ys.min() - margin, xs.max() - margin, ys.max() - margin)
        assert _box_iou(box, (x, y, x + w, y + h)) >= 0.9  # observed 1.0 (exact) on the images checked


def _box_iou(a, b) -> float:
    iw = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - iw * ih
    return iw * ih / union


# ---------------------------------------------------------------------- behaviour
def _assert_same_render(a: RenderOutput, b: RenderOutput, max_pixels: int = 50) -> None:
    """Same silhouettes, and all but a few pixels within 1 colour level and 0.1 mm of depth.

    The same view drawn at another place of the atlas (another window offset) rounds a few
    interpolated values differently (observed: up to 12 pixels 1 level apart, depth 2e-5 m); near a
    normals wrap seam that can flip a channel by up to 247 levels; culled and two-sided renders differ
    on a few silhouette ties (observed 5 pixels)."""
    assert torch.equal(a.depth > 0, b.depth > 0)
    assert ((a.depth - b.depth).abs() > 1e-4).sum() <= max_pixels
    for x, y in ((a.rgb, b.rgb), (a.normals, b.normals)):
        assert ((x - y).abs().amax(dim=1) * 255 > 1.01).sum() <= max_pixels


def test_batch_order_chunks_and_depth_only_agree(renderer, renders, lmo_db, sphere_mesh):
    labels = ["obj_000005", "sphere", "obj_000005", "obj_000001"]
    TCO = torch.from_numpy(np.stack([renders["obj_TCO"], renders["sphere_TCO"][1], renders["obj_TCO"],
                                     renders["obj_TCO"]]))
    K = torch.from_numpy(np.stack([renders["obj_K_crop"], renders["sphere_K"], renders["obj_K_crop"],
                                   renders["obj_K_crop"]]))
    batch = renderer.render(labels, TCO, K, (H, W))
    _assert_same_render(RenderOutput(*(t[0:1] for t in (batch.rgb, batch.normals, batch.depth))),
                        RenderOutput(*(t[2:3] for t in (batch.rgb, batch.normals, batch.depth))))
    single = renderer.render(labels[1:2], TCO[1:2], K[1:2], (H, W))
    _assert_same_render(single, RenderOutput(batch.rgb[1:2], batch.normals[1:2], batch.depth[1:2]))
    assert torch.equal(renderer.render_depth(labels, TCO, K, (H, W)), batch.depth)
    # One view per chunk, always two-sided: the same images (culling is exact up to ties on edges).
    chunked = Renderer([lmo_db["obj_000005"], lmo_db["obj_000001"], sphere_mesh], max_atlas_pixels=1,
                       cull_back_faces=False)
    try:
        two_sided = chunked.render(labels, TCO, K, (H, W))
    finally:
        chunked.close()
    _assert_same_render(two_sided, batch)


def test_views_stay_in_their_band_and_clip(renderer, renders):
    K = torch.from_numpy(np.tile(renders["sphere_K"][None], (4, 1, 1)))
    TCO = torch.from_numpy(np.tile(np.eye(4), (4, 1, 1)))
    TCO[0, 2, 3] = 0.3    # fills the image and beyond
    TCO[1, 0, 3] = 5.0    # far outside the image
    TCO[2, 2, 3] = -0.5   # behind the camera
    TCO[3, 2, 3] = 0.12   # the near plane (0.1 m) cuts the sphere (radius 5 cm): the inside shows
    out = renderer.render(["sphere"] * 4, TCO, K, (H, W))
    assert (out.depth[0] > 0).float().mean() > 0.15
    assert out.depth[1].abs().max() == 0 and out.rgb[1].abs().max() == 0
    assert out.depth[2].abs().max() == 0 and out.normals[2].abs().max() == 0
    depth3 = out.depth[3, 0][out.depth[3, 0] > 0]
    assert depth3.numel() > 0 and depth3.min() >= 0.1 - 1e-4


def test_colors_white_default_and_texture(renderer):
    # A 10 cm square facing the camera: top-left image corner (x -, y -) gets uv (0, 1) = image row 0.
    a = 0.05
    vertices = np.array([[-a, -a, 0], [a, -a, 0], [a, a, 0], [-a, a, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    normals = np.tile([0.0, 0.0, -1.0], (4, 1))
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
    texture = np.zeros((64, 64, 3), np.uint8)
    texture[:32, :32] = (255, 0, 0)
    texture[:32, 32:] = (0, 255, 0)
    texture[32:, :32] = (0, 0, 255)
    texture[32:, 32:] = (255, 255, 0)
    renderer.add_meshes([Mesh("white_square", None, vertices, faces, None, None, None, normals),
                         Mesh("textured_square", None, vertices, faces, None, uv, texture, normals)])
    TCO = torch.from_numpy(np.tile(np.eye(4), (2, 1, 1)))
    TCO[:, 2, 3] = 0.5
    K = torch.tensor([[[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]]] * 2)
    out = renderer.render(["white_square", "textured_square"], TCO, K, (H, W))
    assert (_u8(out.rgb[0])[out.depth[0, 0].numpy() > 0] == 255).all()   # no colours: white (official)
    rgb = _u8(out.rgb[1])
    # The square spans u, v in [110, 210] x [70, 170]; quadrant centres:
    assert rgb[95, 135].tolist() == [255, 0, 0] and rgb[95, 185].tolist() == [0, 255, 0]
    assert rgb[145, 135].tolist() == [0, 0, 255] and rgb[145, 185].tolist() == [255, 255, 0]
    # Normal (0, 0, -1) in OpenCV axes = (0, -1, 0) in Panda axes: R = f(0) = 124 on the seam, G = f(-1) = 124.
    assert _u8(out.normals[1])[120, 160].tolist() == [124, 124, 124]
    assert float(out.depth[1, 0, 120, 160]) == pytest.approx(0.5, abs=1e-5)


def test_bad_inputs_raise_value_error(renderer, renders):
    TCO = torch.from_numpy(renders["obj_TCO"][None]).clone()
    K = torch.from_numpy(renders["obj_K_crop"][None]).clone()
    renderer.render(["obj_000005"], TCO, K)  # valid
    with pytest.raises(ValueError, match="unknown object label"):
        renderer.render(["no_such_object"], TCO, K)
    with pytest.raises(ValueError, match="K has non-finite"):
        renderer.render(["obj_000005"], TCO, torch.where(torch.eye(3).bool(), torch.nan, K))
    with pytest.raises(ValueError, match="fx or fy"):
        singular = K.clone()
        singular[0, 1, 1] = 0
        renderer.render(["obj_000005"], TCO, singular)
    with pytest.raises(ValueError, match="TCO has non-finite"):
        nan_pose = TCO.clone()
        nan_pose[0, 0, 3] = torch.nan
        renderer.render(["obj_000005"], nan_pose, K)
    with pytest.raises(ValueError, match="singular"):
        renderer.render(["obj_000005"], torch.zeros(1, 4, 4), K)
    with pytest.raises(ValueError, match=r"TCO must be \[B, 4, 4\]"):
        renderer.render(["obj_000005"], TCO[:, :3], K)
    with pytest.raises(ValueError, match=r"K must be \[B, 3, 3\]"):
        renderer.render(["obj_000005", "obj_000005"], TCO.repeat(2, 1, 1), K)
    with pytest.raises(ValueError, match="resolution"):
        renderer.render(["obj_000005"], TCO, K, resolution=(0, 320))
    with pytest.raises(ValueError, match="outputs"):
        renderer.render(["obj_000005"], TCO, K, outputs=("mask",))


# ---------------------------------------------------------------------- helpers of the renderer
def test_normals_encoding_ramp():
    assert ramp_texel(np.arange(32)).tolist() == [np.floor(k * 255 / 32) for k in range(32)]
    assert ramp_texel(np.array([-1, 32])).tolist() == [247, 0]         # REPEAT wrap
    # Texel centres give the texel value; halfway between texels 3 and 4 the mean; c = 0 sits on the
    # seam between texel 31 (247) and texel 0 (0); negative components wrap (frac).
    c = np.array([3.5 / 32, 4.0 / 32, 0.0, -1.0 + 3.5 / 32])
    assert encode_normals(np.stack([c, c, c], -1))[:, 0].tolist() == [23, 27, 124, 23]


def test_orientation_and_draw_order_keep_the_triangles(lmo_db):
    mesh = lmo_db["obj_000005"]  # closed, but 7 faces wound the other way
    oriented = orient_closed_mesh(mesh.vertices, mesh.faces)
    assert oriented is not None
    assert np.array_equal(np.sort(oriented, axis=1), np.sort(mesh.faces, axis=1))
    v = mesh.vertices[oriented]
    normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert np.einsum("fi,fi->f", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() > 0  # outward: positive volume
    assert (np.einsum("fi,fi->f", normals, mesh.vertex_normals[oriented].mean(1)) > 0).mean() > 0.99
    assert orient_closed_mesh(mesh.vertices, mesh.faces[1:]) is None            # open mesh
    order, faces = cache_friendly_order(mesh.vertices, oriented)
    assert sorted(map(tuple, np.sort(order[faces], axis=1))) == sorted(map(tuple, np.sort(oriented, axis=1)))
