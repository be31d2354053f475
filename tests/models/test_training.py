"""Four optimisation steps on one real KITTI frame, labelled from its 3D boxes, drive the loss down."""

from __future__ import annotations

import pytest
import torch

from fuseseg.models import SegmentationLoss, build_model

INPUTS = ("range_image", "mask", "image", "corr_range_xy", "corr_image_xy", "corr_mask")


@pytest.mark.slow
@pytest.mark.parametrize(("name", "kwargs"), [("sqseg", {}), ("fuseseg", {"num_control_points": 48})])
def test_loss_goes_down_on_a_real_frame(name: str, kwargs: dict, kitti_batch: dict) -> None:
    labels, mask = kitti_batch["labels"], kitti_batch["mask"]
    counts = torch.bincount(labels[mask], minlength=4)
    assert counts[0] > 0 and counts[1:].sum() > 0  # background and objects from the label_2 boxes
    torch.manual_seed(0)
    model = build_model(name, dropout=0.0, **kwargs).train()  # no dropout: the before / after losses compare
    loss_fn = SegmentationLoss()
    # The paper's optimiser (docs/paper.md): SGD, momentum 0.9, weight decay 1e-4, gradient norm clipped at 1;
    # a larger step than its 0.01 so that four steps show the trend.
    optimizer = torch.optim.SGD(model.parameters(), lr=0.05, momentum=0.9, weight_decay=1e-4)
    inputs = {k: kitti_batch[k] for k in INPUTS}
    losses = []
    for _ in range(4):
        loss = loss_fn(model(**inputs), labels, mask)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        losses.append(float(loss.detach()))
    with torch.no_grad():
        final = float(loss_fn(model(**inputs), labels, mask))
    print(f"\n{name} loss per step: {[round(v, 3) for v in [*losses, final]]}")
    assert all(torch.isfinite(torch.tensor(losses)))
    assert final < 0.7 * losses[0], [*losses, final]
