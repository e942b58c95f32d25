"""The depth-agreement score and depth shift of the geometric model, on hand-made depth rows whose
classification is known."""
import pytest
import torch

from megapose_core.geometric.depth_agreement import depth_agreement, depth_shift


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
