"""Region proposals of the object search (``geometric/segmentation.py``) on depth images made by hand: a
table with two boxes and a cylinder, the same objects floating with no table in view, a support plane found
by RANSAC, and the pixels explained by accepted objects left out."""
import numpy as np

from megapose_core.geometric.segmentation import SegmentationSettings, fit_plane_ransac, propose_regions

K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
H, W = 480, 640


def _scene(table: bool) -> tuple[np.ndarray, list]:
    """Depth [H, W]: (optionally) a table plane seen from 50° above at 0.9 m, and three objects as
    fronto-parallel faces 5 cm in front of the table (without it: floating at 0.8, 0.95 and 1.1 m): boxes of
    pixels [(x1, y1, x2, y2)] returned."""
    v, u = np.mgrid[:H, :W]
    if table:
        normal = np.array([0.0, -np.sin(np.radians(50)), -np.cos(np.radians(50))])
        rays = np.stack(((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)), -1)
        z = 0.9 / -(rays @ normal)
        depth = np.where((z > 0) & (z < 3), z, 0)
    else:
        depth = np.zeros((H, W))
    boxes = [(150, 200, 230, 300), (300, 180, 360, 260), (420, 230, 520, 330)]
    for k, (x1, y1, x2, y2) in enumerate(boxes):
        under = depth[y2 - 1, (x1 + x2) // 2] if table else 0.85 + 0.15 * k
        depth[y1:y2, x1:x2] = under - 0.05
    depth += np.random.default_rng(0).normal(0, 0.0008, depth.shape) * (depth > 0)
    return depth.astype(np.float32), boxes


def _best_iou(regions, box) -> float:
    def iou(a, b):
        iw = max(0, min(a[2], b[2]) - max(a[0], b[0]))
        ih = max(0, min(a[3], b[3]) - max(a[1], b[1]))
        inter = iw * ih
        return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)
    return max((iou(r.box, box) for r in regions), default=0.0)


def test_objects_on_a_table_are_segmented_and_the_table_removed():
    depth, boxes = _scene(table=True)
    seg = propose_regions(depth, K)
    assert len(seg.planes) >= 1 and seg.support.mean() > 0.4      # the table: most of the image
    normal, offset = seg.planes[0]
    assert offset > 0 and abs(normal @ np.array([0.0, -np.sin(np.radians(50)), -np.cos(np.radians(50))])) > 0.99
    assert all(_best_iou(seg.regions, box) > 0.9 for box in boxes), [r.box for r in seg.regions]
    assert all(r.pixels >= SegmentationSettings().min_pixels for r in seg.regions)
    face = max(seg.regions, key=lambda r: _best_iou([r], boxes[0]))
    expected = np.array([100, 80]) * face.depth / K[0, 0]               # its 100 × 80 px at its depth
    assert np.abs(face.extents[:2] - expected).max() < 0.01 and face.extents[2] < 0.01


def test_no_table_in_view_still_gives_the_objects():
    depth, boxes = _scene(table=False)
    seg = propose_regions(depth, K)
    assert seg.planes == [] or seg.support.sum() < 0.5 * (depth > 0).sum()
    assert all(_best_iou(seg.regions, box) > 0.9 for box in boxes)


def test_explained_pixels_are_left_out():
    depth, boxes = _scene(table=True)
    s = SegmentationSettings()
    explained = np.zeros((H, W), bool)
    x1, y1, x2, y2 = boxes[0]
    explained[y1:y2, x1:x2] = True
    seg = propose_regions(depth, K, s, exclude=explained[::s.downsample, ::s.downsample])
    assert _best_iou(seg.regions, boxes[0]) < 0.1 and _best_iou(seg.regions, boxes[1]) > 0.9


def test_ransac_finds_a_plane_among_outliers():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.5, 0.5, (800, 2))
    plane = np.stack((xy[:, 0], xy[:, 1], 1.0 + 0.3 * xy[:, 0]), -1)          # z = 1 + 0.3 x
    clutter = rng.uniform([-0.5, -0.5, 0.6], [0.5, 0.5, 0.95], (400, 3))
    normal, offset = fit_plane_ransac(np.concatenate((plane, clutter)), 0.005, 200, rng)
    expected = np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0.0, -1.0])
    assert abs(abs(normal @ expected) - 1) < 1e-3
    assert np.abs(plane @ normal + offset).max() < 0.003
