"""Window label helpers (srwm/datasets/window_labels.py) without a dataset."""

import torch

from srwm.datasets.window_labels import boxes_to_patch_distribution


def test_boxes_to_patch_distribution():
    boxes = torch.tensor([[[0.0, 0.0, 0.5, 0.5], [0.4, 0.4, 0.41, 0.41]]])
    d = boxes_to_patch_distribution(boxes, torch.tensor([[True, True]]), grid=4)
    assert d.shape == (1, 32)
    torch.testing.assert_close(d.sum(-1), torch.ones(1))
    view0 = d[0, :16].view(4, 4)
    assert torch.all(view0[:2, :2] > 0) and view0[2:].sum() == 0
    assert (d[0, 16:] > 0).sum() == 1  # tiny box -> its centre patch
    none = boxes_to_patch_distribution(boxes, torch.tensor([[False, False]]), grid=4)
    assert none.sum() == 0
