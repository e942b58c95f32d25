"""The depth-agreement score and depth shift of the geometric model, on hand-made depth rows whose
classification is known, and the box helpers against each other."""
import pytest
import torch

from megapose_core.inference.depth_agreement import (box_iou, depth_agreement, depth_shift, grid_masked_boxes,
                                                     masked_boxes)


def test_agree_free_occluded_and_missing_are_told_apart():
    tau = 0.01
    #                 agree exact, agree 5 mm, free space, occluder, missing, not rendered
    rendered = torch.tensor([[1.000, 1.000, 1.000, 1.000, 1.000, 0.0]])
    observed = torch.tensor([1.000, 1.005, 1.200, 0.800, 0.000, 1.0])
    a = depth_agreement(rendered, observed, tau, min_samples=1)
    assert (a.n_agree.item(), a.n_free.item(), a.n_occluded.item()) == (2, 1, 1)
    # weights 1 and 1 - 0.5² over 2 agreeing + 1 conflicting pixels
    assert a.score.item() == pytest.approx((1 + 0.75) / 3, abs=1e-5)
    assert a.visible.tolist() == [[True, True, True, False, True, False]]


def test_score_is_in_unit_range_and_needs_enough_samples():
    rendered = torch.full((3, 50), 0.5)
    observed = torch.stack((torch.full((50,), 0.5), torch.full((50,), 0.9), torch.zeros(50)))
    a = depth_agreement(rendered, observed, 0.01)
    assert a.score.tolist() == pytest.approx([1.0, 0.0, 0.0])
    few = depth_agreement(rendered[:, :5], observed[:, :5], 0.01)   # 5 < MIN_SAMPLES
    assert few.score.tolist() == [0.0, 0.0, 0.0]


def test_depth_shift_ignores_background_and_occluders():
    n = 100
    rendered = torch.full((1, n), 0.90)
    observed = torch.full((n,), 0.95)       # the surface is 5 cm farther than rendered
    observed[:30] = 2.0                     # background behind
    observed[30:45] = 0.5                   # an occluder in front
    observed[45:50] = 0.0                   # holes
    shift = depth_shift(rendered, observed, window=0.03)
    assert shift.item() == pytest.approx(0.05, abs=1e-6)
    assert depth_shift(torch.zeros(1, n), observed, 0.03).item() == 0.0   # nothing rendered: no shift


def test_grid_boxes_equal_per_pixel_boxes_and_iou():
    h, w = 6, 8
    cols = torch.arange(w, dtype=torch.float64) * 2 + 10     # a crop at 2 image pixels per crop pixel
    rows = torch.arange(h, dtype=torch.float64) * 2 + 20
    mask = torch.zeros(2, h, w, dtype=torch.bool)
    mask[0, 1:4, 2:7] = True
    grid = grid_masked_boxes(mask, cols, rows, half_pixel=1.0)
    flat = masked_boxes(mask.reshape(2, -1), cols.repeat(h), rows.repeat_interleave(w), half_pixel=1.0)
    assert torch.equal(grid, flat)
    assert grid[0].tolist() == [10 + 4 - 0.5, 20 + 2 - 0.5, 10 + 12 + 1.5, 20 + 6 + 1.5]
    assert grid[1].tolist() == [0, 0, 0, 0]
    # image pixels (half 0.5): x2 = max u + 1, as BOP boxes
    box = masked_boxes(torch.tensor([[True, True]]), torch.tensor([3.0, 7.0]), torch.tensor([5.0, 5.0]))
    assert box[0].tolist() == [3, 5, 8, 6]
    a = torch.tensor([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 0.0, 0.0]])
    assert box_iou(a, torch.tensor([5.0, 0.0, 15.0, 10.0])).tolist() == pytest.approx([50 / 150, 0.0])
