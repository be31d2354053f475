"""camera_occlusion_mask: smoke, exceptions, shapes, values against the documented rule, torch.compile.

The reference is the rule of the docstring written out directly in numpy: a dense z-buffer (the nearest depth per
window pixel) padded with inf, and for every point the minimum over each window read offset by offset (the
implementation uses separable sliding minima instead). A point of depth d is hidden by d' when
d > (1 + rel) d' + abs; it is occluded when a hiding depth lies in its ``(2 rx + 1) x (2 ry + 1)`` footprint, or when
the nearest depths left and right (within ``sx`` columns, ``2 ry + 1`` rows) or above and below (within ``sy`` rows,
``2 rx + 1`` columns) both hide it and agree (far <= (1 + rel) near + abs).

There is no gradient case: the result is a boolean mask (piecewise constant in the positions and depths), so
inputs that require grad are accepted and the result carries none.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fuseseg_geo import camera_occlusion_mask

IMAGE_SIZE = (24, 40)


def _reference(
    xy: np.ndarray,
    depth: np.ndarray,
    image_size: tuple[int, int],
    mask: np.ndarray | None = None,
    radius: tuple[int, int] = (1, 2),
    rel: float = 0.2,
    abs_m: float = 0.3,
    span: tuple[int, int] = (8, 10),
    scale: np.ndarray | None = None,
) -> np.ndarray:
    xy, depth = xy.astype(np.float64), depth.astype(np.float64)
    batch, num, _ = xy.shape
    height, width = image_size
    (rx, ry), (sx, sy) = radius, span
    valid = np.ones((batch, num), bool) if mask is None else mask
    out = np.zeros((batch, num), bool)
    with np.errstate(invalid="ignore"):
        col, row = np.floor(xy[..., 0]), np.floor(xy[..., 1])
        inside = valid & (depth > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    pad = max(ry, sy), max(rx, sx)
    for b in range(batch):
        s = 1.0 if scale is None else float(scale[b])
        idx = np.flatnonzero(inside[b])
        if idx.size == 0:
            continue
        c = np.floor(xy[b, idx, 0] / s).astype(np.int64) + pad[1]
        r = np.floor(xy[b, idx, 1] / s).astype(np.int64) + pad[0]
        z = depth[b, idx]
        zbuffer = np.full((r.max() + pad[0] + 1, c.max() + pad[1] + 1), np.inf)
        np.minimum.at(zbuffer, (r, c), z)

        def window(
            rows: range, cols: range, r: np.ndarray = r, c: np.ndarray = c, zb: np.ndarray = zbuffer
        ) -> np.ndarray:
            values = np.full(r.shape, np.inf)
            for dr in rows:
                for dc in cols:
                    values = np.minimum(values, zb[r + dr, c + dc])
            return values

        def hidden_by(nearer: np.ndarray, z: np.ndarray = z) -> np.ndarray:
            return z > nearer * (1 + rel) + abs_m

        def bracket(a: np.ndarray, b_: np.ndarray) -> np.ndarray:
            near, far = np.minimum(a, b_), np.maximum(a, b_)
            return hidden_by(far) & (far <= near * (1 + rel) + abs_m)

        rows, cols = range(-ry, ry + 1), range(-rx, rx + 1)
        occluded = hidden_by(window(rows, cols))
        if sy > 0:
            occluded |= bracket(window(range(-sy, 0), cols), window(range(1, sy + 1), cols))
        if sx > 0:
            occluded |= bracket(window(rows, range(-sx, 0)), window(rows, range(1, sx + 1)))
        out[b, idx] = occluded
    return out


def _scene(batch: int, num: int, seed: int, image_size: tuple[int, int] = IMAGE_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Points of a near surface (depth ~5 m) in front of a far one (~20 m) with some points straying outside.

    Depth levels and sub-pixel offsets keep every comparison of the rule far from its threshold, so that it reads
    the same in any floating dtype.
    """
    rng = np.random.default_rng(seed)
    height, width = image_size
    cells = np.stack([rng.integers(-2, width + 2, (batch, num)), rng.integers(-2, height + 2, (batch, num))], -1)
    xy = cells + rng.uniform(0.2, 0.8, (batch, num, 2))
    near = (xy[..., 0] > width * 0.3) & (xy[..., 0] < width * 0.6) & (rng.random((batch, num)) < 0.6)
    depth = np.where(near, rng.uniform(4.8, 5.2, (batch, num)), rng.uniform(19.0, 21.0, (batch, num)))
    depth[rng.random((batch, num)) < 0.03] = -1.0  # behind the camera
    return xy, depth


def _tensors(xy: np.ndarray, depth: np.ndarray, device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, ...]:
    return torch.from_numpy(xy).to(device, dtype), torch.from_numpy(depth).to(device, dtype)


class TestCameraOcclusionMask:
    def test_smoke(self, device: torch.device, dtype: torch.dtype) -> None:
        xy = torch.tensor([[[10.5, 10.5], [11.5, 12.5], [40.5, 10.5]]], device=device, dtype=dtype)
        depth = torch.tensor([[5.0, 20.0, 20.0]], device=device, dtype=dtype)
        out = camera_occlusion_mask(xy, depth, (32, 64))
        assert out.dtype == torch.bool and out.device.type == device.type
        assert out.tolist() == [[False, True, False]]  # the second point sits right behind the first

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [
            ({"image_xy": torch.zeros(1, 4, 3)}, "image_xy"),
            ({"image_xy": torch.zeros(4, 2)}, "image_xy"),
            ({"image_xy": torch.zeros(1, 4, 2, dtype=torch.int64)}, "image_xy"),
            ({"depth": torch.ones(1, 5)}, "depth"),
            ({"depth": torch.ones(1, 4, dtype=torch.int64)}, "depth"),
            ({"image_size": (0, 10)}, "image_size"),
            ({"image_size": (10,)}, "image_size"),
            ({"mask": torch.ones(1, 5, dtype=torch.bool)}, "mask"),
            ({"radius_px": -1}, "radius_px"),
            ({"radius_px": (1, 2, 3)}, "radius_px"),
            ({"span_px": (1.5, 2)}, "span_px"),
            ({"rel_tolerance": -0.1}, "rel_tolerance"),
            ({"abs_tolerance_m": float("nan")}, "abs_tolerance_m"),
            ({"pixel_scale": 0.0}, "pixel_scale"),
            ({"pixel_scale": torch.ones(3)}, "pixel_scale"),
        ],
    )
    def test_exception(self, kwargs: dict, name: str) -> None:
        args = {"image_xy": torch.zeros(1, 4, 2), "depth": torch.ones(1, 4), "image_size": (10, 10), **kwargs}
        with pytest.raises((ValueError, TypeError), match=name):
            camera_occlusion_mask(**args)

    @pytest.mark.parametrize(("batch", "num"), [(1, 0), (3, 0), (1, 1), (2, 50), (4, 7)])
    def test_cardinality(self, batch: int, num: int, device: torch.device) -> None:
        xy, depth = _tensors(*_scene(batch, num, seed=num), device, torch.float32)
        assert camera_occlusion_mask(xy, depth, IMAGE_SIZE).shape == (batch, num)
        nothing = torch.zeros(batch, num, dtype=torch.bool, device=device)
        assert torch.equal(camera_occlusion_mask(xy, depth, IMAGE_SIZE, mask=nothing), nothing)

    @pytest.mark.parametrize("seed", range(3))
    @pytest.mark.parametrize(
        "options",
        [
            {},
            {"radius_px": 0, "span_px": 0},
            {"radius_px": (2, 1), "span_px": (3, 0)},
            {"radius_px": (0, 3), "span_px": (0, 4), "rel_tolerance": 0.0, "abs_tolerance_m": 3.0},
        ],
        ids=["default", "own-pixel", "wide-no-vertical", "tall-no-horizontal"],
    )
    def test_feature_against_rule(self, seed: int, options: dict, device: torch.device, dtype: torch.dtype) -> None:
        xy, depth = _scene(3, 300, seed)
        mask = np.random.default_rng(seed + 10).random((3, 300)) > 0.1
        image_xy, z = _tensors(xy, depth, device, dtype)
        out = camera_occlusion_mask(image_xy, z, IMAGE_SIZE, mask=torch.from_numpy(mask).to(device), **options)
        radius, span = (options.get(k, d) for k, d in (("radius_px", (1, 2)), ("span_px", (8, 10))))
        expected = _reference(
            image_xy.cpu().double().numpy(),  # the reference sees the same rounded input
            z.cpu().double().numpy(),
            IMAGE_SIZE,
            mask,
            radius=(radius, radius) if isinstance(radius, int) else radius,
            span=(span, span) if isinstance(span, int) else span,
            rel=options.get("rel_tolerance", 0.2),
            abs_m=options.get("abs_tolerance_m", 0.3),
        )
        assert expected.any() and not expected.all()  # the scene exercises both outcomes
        np.testing.assert_array_equal(out.cpu().numpy(), expected)

    @pytest.mark.parametrize("scale", [0.5, 2.0, "per-sample"])
    def test_feature_pixel_scale(self, scale: object, device: torch.device) -> None:
        xy, depth = _scene(3, 400, seed=7, image_size=(48, 80))
        per_sample = np.array([0.5, 1.0, 2.0]) if scale == "per-sample" else np.full(3, scale)
        pixel_scale = torch.from_numpy(per_sample).to(device) if scale == "per-sample" else scale
        image_xy, z = _tensors(xy, depth, device, torch.float64)
        out = camera_occlusion_mask(image_xy, z, (48, 80), pixel_scale=pixel_scale)
        np.testing.assert_array_equal(out.cpu().numpy(), _reference(xy, depth, (48, 80), scale=per_sample))

    def test_feature_real_frames(self, frames: dict) -> None:
        for frame in frames.values():
            c = frame.correspondences
            xy, depth = c.image_xy[c.valid][None].double(), c.depth[c.valid][None].double()
            out = camera_occlusion_mask(xy, depth, (375, 1242))
            expected = _reference(xy.numpy(), depth.numpy(), (375, 1242))
            assert 0 < expected.sum() < 0.1 * expected.size  # a few hundred of the ~18k points
            np.testing.assert_array_equal(out.numpy(), expected)

    def test_nearest_point_is_never_occluded(self) -> None:
        xy, depth = _scene(4, 200, seed=3)
        out = camera_occlusion_mask(*_tensors(xy, depth, torch.device("cpu"), torch.float64), IMAGE_SIZE)
        for b in range(4):
            inside = (
                (depth[b] > 0) & (xy[b] >= 0).all(-1) & (xy[b, :, 0] < IMAGE_SIZE[1]) & (xy[b, :, 1] < IMAGE_SIZE[0])
            )
            nearest = np.flatnonzero(inside)[np.argmin(depth[b][inside])]
            assert not out[b, nearest]

    def test_gradcheck_not_differentiable(self) -> None:
        xy, depth = _scene(2, 100, seed=4)
        image_xy, z = (t.requires_grad_() for t in _tensors(xy, depth, torch.device("cpu"), torch.float64))
        out = camera_occlusion_mask(image_xy, z, IMAGE_SIZE)
        assert not out.requires_grad
        np.testing.assert_array_equal(out.numpy(), _reference(xy, depth, IMAGE_SIZE))

    @pytest.mark.slow
    def test_dynamo(self, device: torch.device) -> None:
        # Data-dependent buffer sizes: graph breaks are expected, the result must not change.
        torch._dynamo.reset()
        compiled = torch.compile(camera_occlusion_mask, backend="eager")
        image_xy, z = _tensors(*_scene(2, 200, seed=5), device, torch.float32)
        assert torch.equal(compiled(image_xy, z, IMAGE_SIZE), camera_occlusion_mask(image_xy, z, IMAGE_SIZE))
