"""Sparse viewpoint models (``megapose_core.geometric.sparse_viewpoints``) against renders of the same mesh
(an independent reference: the GL rasteriser): visible points lie on the rendered surface, contour points on
the rendered silhouette's outline with outward directions; the disk cache; the batched gather."""
import numpy as np
import pytest
import torch
from scipy.ndimage import binary_erosion, distance_transform_edt, gaussian_filter

from megapose_core.examples import bundled_example
from megapose_core.geometric import sparse_viewpoints as sv
from megapose_core.meshes import MeshDatabase, load_mesh

SMALL = sv.ViewpointSettings(sphere_subdivisions=1, n_points=256, n_contour=64, n_dense=30000)
H, W = 240, 320
F = 300.0


@pytest.fixture(scope="module")
def mesh():
    ex = bundled_example()
    return MeshDatabase.from_folder(ex.meshes_dir)[ex.label]


@pytest.fixture(scope="module")
def model(mesh):
    return sv.build_viewpoint_model(mesh, SMALL)


def look_from(direction: np.ndarray, distance: float) -> np.ndarray:
    """TCO [4, 4] of a camera on the ray ``direction`` (object frame), ``distance`` away, looking at the origin."""
    z = -direction / np.linalg.norm(direction)                      # camera optical axis, object frame
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_oc = np.stack((x, y, z), 1)                                   # camera axes in the object frame
    T = np.eye(4)
    T[:3, :3] = R_oc.T
    T[:3, 3] = -R_oc.T @ (direction / np.linalg.norm(direction) * distance)
    return T


def test_geodesic_view_directions():
    for s, n in ((0, 12), (1, 42), (2, 162), (3, 642)):
        d = sv.geodesic_view_directions(s)
        assert d.shape == (n, 3) and np.allclose(np.linalg.norm(d, axis=1), 1)
    d = sv.geodesic_view_directions(3)
    # Every direction of the sphere is within ~5° of a viewpoint.
    probe = np.random.default_rng(0).normal(size=(2000, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    assert np.degrees(np.arccos((probe @ d.T).max(1).clip(-1, 1))).max() < 6.0


def test_shapes_and_frames(model):
    V, P, C = 42, SMALL.n_points, SMALL.n_contour
    assert model.points.shape == model.normals.shape == (V, P, 3) and model.point_valid.shape == (V, P)
    assert model.contour_points.shape == model.contour_directions.shape == (V, C, 3)
    assert model.point_valid.all() and model.contour_valid.mean() > 0.95
    facing = np.einsum("vpk,vk->vp", model.normals, model.view_directions)
    assert (facing > 0).all()                                        # visible points face their viewpoint
    assert np.abs(np.einsum("vck,vk->vc", model.contour_directions, model.view_directions)).max() < 1e-5
    assert np.allclose(np.linalg.norm(model.contour_directions, axis=-1)[model.contour_valid], 1, atol=1e-5)


def test_points_and_contours_match_renders(mesh, model):
    from megapose_core.rendering import Renderer
    distance = 4 * float(np.linalg.norm(mesh.extents))
    views = np.arange(0, 42, 6)
    TCO = torch.tensor(np.stack([look_from(model.view_directions[v].astype(np.float64), distance) for v in views]),
                       dtype=torch.float32)
    K = torch.tensor([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]], dtype=torch.float32)
    with Renderer([mesh]) as renderer:
        depth = renderer.render_depth([mesh.label] * len(views), TCO, K[None].expand(len(views), 3, 3), (H, W))[:, 0]
    depth = depth.numpy()
    pixel_m = distance / F                                           # one pixel at the object, metres
    for j, v in enumerate(views):
        T = TCO[j].double().numpy()
        cam = model.points[v] @ T[:3, :3].T + T[:3, 3]
        u = np.rint(F * cam[:, 0] / cam[:, 2] + W / 2).astype(int)
        r = np.rint(F * cam[:, 1] / cam[:, 2] + H / 2).astype(int)
        rendered = depth[j, r, u]
        mask = depth[j] > 0
        # Every point is on the rendered silhouette (up to the pixel rounding at its outline) ...
        assert (distance_transform_edt(~mask)[r, u] <= 1.5).all(), v
        # ... and on the visible surface, not on a hidden one.
        on_surface = np.abs(rendered - cam[:, 2]) < 3 * pixel_m
        assert on_surface[rendered > 0].mean() > 0.95, (v, on_surface[rendered > 0].mean())
        # Contour points: on the outline of the rendered silhouette, their directions pointing out of it.
        outline = mask & ~binary_erosion(mask)
        to_outline = distance_transform_edt(~outline)
        cc = model.contour_points[v][model.contour_valid[v]] @ T[:3, :3].T + T[:3, 3]
        cu, cr = F * cc[:, 0] / cc[:, 2] + W / 2, F * cc[:, 1] / cc[:, 2] + H / 2
        assert np.median(to_outline[np.rint(cr).astype(int), np.rint(cu).astype(int)]) <= 1.5
        d = model.contour_directions[v][model.contour_valid[v]] @ T[:3, :3].T
        d2 = d[:, :2] / np.linalg.norm(d[:, :2], axis=1, keepdims=True)
        out_u, out_r = np.rint(cu + 4 * d2[:, 0]).astype(int), np.rint(cr + 4 * d2[:, 1]).astype(int)
        in_u, in_r = np.rint(cu - 4 * d2[:, 0]).astype(int), np.rint(cr - 4 * d2[:, 1]).astype(int)
        ok = (out_u >= 0) & (out_u < W) & (out_r >= 0) & (out_r < H) & (in_u >= 0) & (in_u < W) & (in_r >= 0) & (in_r < H)
        outside, inside = (~mask[out_r[ok], out_u[ok]]).mean(), mask[in_r[ok], in_u[ok]].mean()
        # Against the outward normal of the rendered silhouette (gradient of its blurred mask).
        blurred = gaussian_filter(mask.astype(np.float64), 2.0)
        gr, gu = np.gradient(blurred)
        ref = -np.stack((gu, gr), -1)[np.rint(cr).astype(int), np.rint(cu).astype(int)]
        ref /= np.maximum(np.linalg.norm(ref, axis=1, keepdims=True), 1e-12)
        angle = np.degrees(np.arccos(np.clip((ref * d2).sum(1), -1, 1)))
        print(v, outside, inside, np.median(angle), np.percentile(angle, 90))
        assert outside > 0.8 and inside > 0.8 and np.median(angle) < 20


def test_colours_follow_the_mesh(mesh, model):
    assert mesh.vertex_colors is not None or mesh.texture is not None
    assert model.colors is not None and model.colors.dtype == np.uint8 and model.colors.shape == model.points.shape
    # A two-colour copy of the mesh gives those colours (and blends of them along the faces between); a
    # one-colour copy (a CAD default, or trimesh's grey stand-in for a missing texture file) and a mesh
    # without colour give none: no colour evidence.
    import dataclasses
    two = np.tile(np.array([[200, 10, 30, 255]], np.uint8), (len(mesh.vertices), 1))
    two[mesh.vertices[:, 0] > np.median(mesh.vertices[:, 0])] = (20, 40, 220, 255)
    settings = sv.ViewpointSettings(sphere_subdivisions=0, n_points=64, n_contour=16, n_dense=5000)
    colors = sv.build_viewpoint_model(dataclasses.replace(mesh, vertex_colors=two, uv=None, texture=None), settings).colors
    assert colors is not None and colors[..., 1].max() <= 40 and (colors[..., 0] == 200).any() and (colors[..., 2] == 220).any()
    red = dataclasses.replace(mesh, vertex_colors=np.tile(np.array([[200, 10, 30, 255]], np.uint8), (len(mesh.vertices), 1)),
                              uv=None, texture=None)
    assert sv.build_viewpoint_model(red, settings).colors is None
    grey = dataclasses.replace(mesh, vertex_colors=None, uv=None, texture=None)
    assert sv.build_viewpoint_model(grey, settings).colors is None


def test_cache_is_keyed_by_content_and_units(mesh, tmp_path, monkeypatch):
    settings = sv.ViewpointSettings(sphere_subdivisions=0, n_points=64, n_contour=16, n_dense=5000)
    first = sv.load_or_build(mesh, settings, tmp_path)
    files = list((tmp_path / "viewpoint_models").glob("*.npz"))
    assert len(files) == 1

    def no_build(*args):
        raise AssertionError("built again instead of read from the cache")

    monkeypatch.setattr(sv, "build_viewpoint_model", no_build)
    again = sv.load_or_build(mesh, settings, tmp_path)
    for a, b in zip((first.points, first.normals, first.contour_points, first.colors),
                    (again.points, again.normals, again.contour_points, again.colors)):
        assert np.array_equal(a, b)
    # The same file read in other units, or other build settings: other keys.
    in_cm = load_mesh(mesh.path, label=mesh.label, units="cm")
    assert sv.mesh_key(in_cm, settings) != sv.mesh_key(mesh, settings)
    assert sv.mesh_key(mesh, sv.ViewpointSettings()) != sv.mesh_key(mesh, settings)


def test_set_gathers_the_nearest_view_in_the_camera_frame(mesh, model):
    vs = sv.SparseViewpointSet({mesh.label: model})
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(5, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    TCO = torch.tensor(np.stack([look_from(d, 0.8) for d in dirs]))
    idx = vs.label_indices([mesh.label] * 5)
    vp = vs.view_points(idx, TCO)
    expected = (dirs @ model.view_directions.T).argmax(1)
    assert np.array_equal(vp.view.numpy(), expected)
    for b in range(5):
        T = TCO[b].numpy()
        ref = model.points[expected[b]] @ T[:3, :3].T + T[:3, 3]
        assert np.allclose(vp.points[b].numpy(), ref, atol=1e-5)
        assert np.allclose(vp.normals[b].numpy(), model.normals[expected[b]] @ T[:3, :3].T, atol=1e-5)
    assert vp.colors is not None and float(vp.colors.max()) <= 1.0
    assert vs.nbytes > model.nbytes * 0.9
