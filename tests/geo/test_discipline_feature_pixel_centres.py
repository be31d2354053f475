"""feature_pixel_centres: smoke, exceptions, shapes, values against loops and affine_grid, torch.compile.

References: a Python loop over the feature pixels (pixel ``(i, j)`` of an ``(h, w)`` map over an ``(H, W)`` frame
sits at ``((j + 0.5) W / w, (i + 0.5) H / h)``), and torch's ``affine_grid`` with the identity at
``align_corners=False``, which lists the same centres in grid_sample's normalised coordinates.
There is no gradient case: the result depends on integer sizes only.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from fuseseg_geo import feature_pixel_centres, frame_to_grid


def _loop_reference(feature_size: tuple[int, int], frame_size: tuple[int, int]) -> list[list[float]]:
    (h, w), (height, width) = feature_size, frame_size
    return [[(j + 0.5) * width / w, (i + 0.5) * height / h] for i in range(h) for j in range(w)]


class TestFeaturePixelCentres:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        out = feature_pixel_centres((1, 2), (64, 512), device=device, dtype=dtype)
        assert out.dtype == dtype and out.device.type == device.type
        assert out.tolist() == [[128.0, 32.0], [384.0, 32.0]]

    @pytest.mark.parametrize("size", [(0, 4), (4, 0), (-1, 4), (4,), (2, 3, 4), (2.0, 4), (2, True)])
    def test_exception(self, size: object) -> None:
        with pytest.raises((ValueError, TypeError), match="feature_size"):
            feature_pixel_centres(size, (64, 512))
        with pytest.raises((ValueError, TypeError), match="frame_size"):
            feature_pixel_centres((4, 4), size)

    @pytest.mark.parametrize(
        ("feature_size", "frame_size"), [((1, 1), (1, 1)), ((3, 5), (64, 512)), ((64, 8), (8, 64))]
    )
    def test_cardinality(
        self, feature_size: tuple[int, int], frame_size: tuple[int, int], device: torch.device
    ) -> None:
        out = feature_pixel_centres(feature_size, frame_size, device=device)
        assert out.shape == (feature_size[0] * feature_size[1], 2)
        assert out.dtype == torch.float32  # the documented default

    @pytest.mark.parametrize(
        ("feature_size", "frame_size"),
        [((64, 64), (64, 512)), ((24, 78), (375, 1242)), ((7, 3), (10, 10)), ((5, 9), (5, 9)), ((16, 32), (4, 8))],
    )
    def test_feature_against_loop(
        self,
        feature_size: tuple[int, int],
        frame_size: tuple[int, int],
        device: torch.device,
        dtype: torch.dtype,
        tolerance: object,
    ) -> None:
        out = feature_pixel_centres(feature_size, frame_size, device=device, dtype=dtype)
        expected = torch.tensor(_loop_reference(feature_size, frame_size), dtype=torch.float64)
        rtol, atol = tolerance(dtype)
        torch.testing.assert_close(out.cpu().double(), expected, rtol=rtol, atol=atol)

    @pytest.mark.parametrize(("feature_size", "frame_size"), [((64, 64), (64, 512)), ((24, 78), (375, 1242))])
    def test_feature_against_affine_grid(
        self, feature_size: tuple[int, int], frame_size: tuple[int, int], device: torch.device
    ) -> None:
        centres = feature_pixel_centres(feature_size, frame_size, device=device, dtype=torch.float64)
        identity = torch.eye(2, 3, dtype=torch.float64, device=device)[None]
        expected = F.affine_grid(identity, (1, 1, *feature_size), align_corners=False).reshape(-1, 2)
        torch.testing.assert_close(frame_to_grid(centres, frame_size), expected, rtol=1e-12, atol=1e-12)

    def test_dynamo(self, device: torch.device, dtype: torch.dtype) -> None:
        torch._dynamo.reset()
        compiled = torch.compile(feature_pixel_centres, fullgraph=True, backend="aot_eager")
        expected = feature_pixel_centres((6, 10), (24, 78), device=device, dtype=dtype)
        torch.testing.assert_close(compiled((6, 10), (24, 78), device, dtype), expected, rtol=0, atol=0)
