"""The class-weighted, mask-normalised cross entropy of SqueezeSeg / FuseSeg."""

from __future__ import annotations

import math

import pytest
import torch

from fuseseg.models import DEFAULT_CLASS_WEIGHTS, SegmentationLoss, segmentation_loss


class TestSegmentationLoss:
    def test_defaults_are_the_papers(self) -> None:
        assert DEFAULT_CLASS_WEIGHTS == (1 / 15, 1.0, 10.0, 10.0)
        assert SegmentationLoss().coefficient == 15.0

    def test_against_reference(self, device: torch.device) -> None:
        logits = torch.randn(2, 4, 5, 7, device=device)
        labels = torch.randint(0, 4, (2, 5, 7), device=device)
        mask = torch.rand(2, 5, 7, device=device) > 0.3
        labels[~mask] = -1  # any ignore value where the mask is false
        weights = torch.tensor(DEFAULT_CLASS_WEIGHTS)
        total, valid = 0.0, 0
        for b, i, j in torch.nonzero(mask).tolist():
            log_p = torch.log_softmax(logits[b, :, i, j].cpu().double(), 0)
            total += -float(log_p[labels[b, i, j]]) * float(weights[labels[b, i, j]])
            valid += 1
        expected = total / valid * 15
        assert math.isclose(float(segmentation_loss(logits, labels, mask)), expected, rel_tol=1e-5)
        assert math.isclose(float(SegmentationLoss().to(device)(logits, labels, mask)), expected, rel_tol=1e-5)

    def test_normalised_by_valid_pixel_count(self) -> None:
        logits = torch.zeros(1, 4, 2, 4)
        labels = torch.ones(1, 2, 4, dtype=torch.long)  # car, weight 1
        mask = torch.zeros(1, 2, 4, dtype=torch.bool)
        mask[0, 0, :2] = True
        assert math.isclose(float(segmentation_loss(logits, labels, mask)), 15 * math.log(4), rel_tol=1e-6)
        labels[0, 0, 0] = 0  # one background pixel: weight 1/15, still divided by 2 valid pixels
        expected = 15 * math.log(4) * (1 / 15 + 1) / 2
        assert math.isclose(float(segmentation_loss(logits, labels, mask)), expected, rel_tol=1e-6)

    def test_mask_defaults_to_labels_in_range(self) -> None:
        logits = torch.randn(1, 4, 3, 3)
        labels = torch.randint(0, 4, (1, 3, 3))
        labels[0, 0] = 255
        torch.testing.assert_close(segmentation_loss(logits, labels), segmentation_loss(logits, labels, labels != 255))

    def test_no_valid_pixel(self) -> None:
        logits = torch.randn(1, 4, 2, 2, requires_grad=True)
        loss = segmentation_loss(logits, torch.zeros(1, 2, 2, dtype=torch.long), torch.zeros(1, 2, 2, dtype=torch.bool))
        loss.backward()
        assert loss.item() == 0.0 and logits.grad is not None

    def test_gradcheck(self) -> None:
        logits = torch.randn(1, 4, 2, 3, dtype=torch.float64, requires_grad=True)
        labels = torch.randint(0, 4, (1, 2, 3))
        mask = torch.rand(1, 2, 3) > 0.3
        assert torch.autograd.gradcheck(lambda x: segmentation_loss(x, labels, mask), (logits,), fast_mode=True)

    def test_exceptions(self) -> None:
        logits = torch.randn(1, 4, 2, 2)
        labels = torch.zeros(1, 2, 2, dtype=torch.long)
        mask = torch.ones(1, 2, 2, dtype=torch.bool)
        with pytest.raises(ValueError, match="labels"):
            segmentation_loss(logits, labels[:, :1], mask)
        with pytest.raises(TypeError, match="integer"):
            segmentation_loss(logits, labels.float(), mask)
        with pytest.raises(ValueError, match=r"in \[0, 4\); found \[7\]"):
            segmentation_loss(logits, labels + 7, mask)
        with pytest.raises(ValueError, match="mask"):
            segmentation_loss(logits, labels, mask.float())
        with pytest.raises(ValueError, match="class_weights needs 4"):
            segmentation_loss(logits, labels, mask, class_weights=(1.0, 2.0))
