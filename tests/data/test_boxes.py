"""label_2 parsing, the class mapping, oriented boxes and points-in-box labels (synthetic cases)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fuseseg.data.boxes import (
    KITTI_CLASS_MAP,
    Boxes3D,
    label_points,
    map_classes,
    parse_kitti_labels,
    read_kitti_labels,
    yaw_of,
)

FRAME_1 = """\
Truck 0.00 0 -1.57 599.41 156.40 629.75 189.25 2.85 2.63 12.34 0.47 1.49 69.44 -1.56
Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57
Cyclist 0.00 3 -1.65 676.60 163.95 688.98 193.93 1.86 0.60 2.02 4.59 1.32 45.84 -1.55
DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10
"""


class TestParseLabels:
    def test_fields(self) -> None:
        labels = parse_kitti_labels(FRAME_1)
        assert [lab.type for lab in labels] == ["Truck", "Car", "Cyclist", "DontCare"]
        car = labels[1]
        assert car.dimensions == (1.67, 1.87, 3.69) and car.location == (-16.53, 2.39, 58.49)
        assert car.rotation_y == 1.57 and car.occluded == 0 and car.bbox[0] == 387.63
        assert [lab.has_box for lab in labels] == [True, True, True, False]

    def test_score_column_and_blank_lines(self) -> None:
        labels = parse_kitti_labels("\nCar 0 0 0 1 2 3 4 1.5 1.6 3.9 1 2 10 0.1 0.87\n\n")
        assert len(labels) == 1 and labels[0].type == "Car"

    def test_wrong_field_count_names_file_and_line(self) -> None:
        with pytest.raises(ValueError, match=r"my\.txt, line 2: expected 15 fields"):
            parse_kitti_labels("Car 0 0 0 1 2 3 4 1.5 1.6 3.9 1 2 10 0.1\nCar 1 2 3\n", source="my.txt")

    def test_non_number(self) -> None:
        with pytest.raises(ValueError, match="line 1: expected numbers"):
            parse_kitti_labels("Car 0 0 x 1 2 3 4 1.5 1.6 3.9 1 2 10 0.1\n")

    def test_missing_file(self, tmp_path) -> None:
        with pytest.raises(FileNotFoundError, match=r"000007\.txt"):
            read_kitti_labels(tmp_path / "000007.txt")


class TestClassMap:
    def test_documented_mapping(self) -> None:
        types = ["Car", "Van", "Pedestrian", "Person_sitting", "Cyclist", "Truck", "Tram", "Misc", "DontCare"]
        assert map_classes(types).tolist() == [1, 1, 2, 2, 3, 0, 0, 0, 0]
        assert set(KITTI_CLASS_MAP) == set(types)

    def test_unknown_type_raises_with_source(self) -> None:
        with pytest.raises(ValueError, match=r"unknown object type\(s\) \['Bus'\] in lab\.txt"):
            map_classes(["Car", "Bus"], source="lab.txt")

    def test_configurable(self) -> None:
        custom = {**KITTI_CLASS_MAP, "Bus": 0, "Truck": 1}
        assert map_classes(["Bus", "Truck"], custom).tolist() == [0, 1]
        with pytest.raises(ValueError, match="ids in"):
            map_classes(["Car"], {"Car": 7})


def _box(center, size, yaw, types=("Car",)) -> Boxes3D:
    return Boxes3D.from_yaw(torch.tensor([center]), torch.tensor([size]), torch.tensor([yaw]), types)


class TestBoxes3D:
    def test_contains_axis_aligned(self) -> None:
        box = _box([10.0, 0.0, -1.0], [4.0, 2.0, 1.5], 0.0)  # x 8..12, y -1..1, z -1..0.5
        pts = [[10, 0, 0], [11.9, 0.9, 0.4], [12.1, 0, 0], [10, 0, -1.1], [10, 0, 0.6], [10, 1.1, 0]]
        pts = torch.tensor(pts, dtype=torch.float64)
        assert box.contains(pts)[:, 0].tolist() == [True, True, False, False, False, False]

    def test_contains_rotated(self) -> None:
        box = _box([0.0, 0.0, 0.0], [4.0, 1.0, 1.0], math.pi / 2)  # length now along y
        pts = torch.tensor([[0.0, 1.9, 0.5], [1.9, 0.0, 0.5], [0.4, -1.9, 0.5]])
        assert box.contains(pts)[:, 0].tolist() == [True, False, True]
        assert yaw_of(box.rotation).item() == pytest.approx(math.pi / 2)

    def test_from_camera_labels_round_trip_identity_calibration(self) -> None:
        # With LiDAR == camera frame rotated (x fwd = z cam, y left = -x cam, z up = -y cam).
        lidar_to_rect = torch.eye(4, dtype=torch.float64)
        lidar_to_rect[:3, :3] = torch.tensor([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
        (label,) = parse_kitti_labels("Car 0 0 0 0 0 0 0 1.5 1.8 4.0 2.0 1.7 20.0 0.0\n")
        box = Boxes3D.from_camera_labels([label], lidar_to_rect)
        # camera (2, 1.7, 20) -> LiDAR (20, -2, -1.7); ry = 0 means length along camera x = LiDAR -y.
        assert box.center[0].tolist() == pytest.approx([20.0, -2.0, -1.7])
        assert box.size[0].tolist() == pytest.approx([4.0, 1.8, 1.5])
        assert abs(math.cos(yaw_of(box.rotation).item())) == pytest.approx(0.0, abs=1e-12)
        inside = torch.tensor([[20.0, -2.0 + 1.9, -1.0], [20.0 + 0.8, -2.0, -0.3]])
        outside = torch.tensor([[20.0 + 1.0, -2.0, -1.0], [20.0, -2.0, -0.1]])
        assert box.contains(inside).all() and not box.contains(outside).any()

    def test_dontcare_dropped(self) -> None:
        boxes = Boxes3D.from_camera_labels(parse_kitti_labels(FRAME_1), torch.eye(4, dtype=torch.float64))
        assert boxes.types == ("Truck", "Car", "Cyclist")

    def test_shape_checks(self) -> None:
        with pytest.raises(ValueError, match="center"):
            Boxes3D(torch.zeros(2, 3), torch.zeros(1, 3), torch.zeros(1, 3, 3), ("Car",))
        with pytest.raises(ValueError, match="lidar_to_rect"):
            Boxes3D.from_camera_labels([], torch.eye(3))


class TestLabelPoints:
    def test_smallest_box_wins_and_background(self) -> None:
        big = _box([10.0, 0.0, 0.0], [6.0, 4.0, 3.0], 0.0, ("Car",))
        small = _box([10.0, 0.0, 0.0], [1.0, 1.0, 2.0], 0.0, ("Pedestrian",))
        truck = _box([30.0, 0.0, 0.0], [2.0, 2.0, 2.0], 0.0, ("Truck",))
        boxes = Boxes3D(
            torch.cat([small.center, big.center, truck.center]),
            torch.cat([small.size, big.size, truck.size]),
            torch.cat([small.rotation, big.rotation, truck.rotation]),
            ("Pedestrian", "Car", "Truck"),
        )
        pts = torch.tensor([[10.0, 0.0, 1.0, 0.1], [12.0, 0.0, 1.0, 0], [30.0, 0.0, 1.0, 0], [50.0, 0, 0, 0]])
        assert label_points(pts, boxes).tolist() == [2, 1, 0, 0]

    def test_nan_points_in_no_box_and_empty_inputs(self) -> None:
        box = _box([0.0, 0.0, 0.0], [2.0, 2.0, 2.0], 0.0)
        pts = torch.tensor([[float("nan"), 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        assert label_points(pts, box).tolist() == [0, 1]
        assert label_points(torch.zeros(0, 4), box).shape == (0,)
        assert label_points(pts, Boxes3D.empty()).tolist() == [0, 0]

    def test_unknown_type(self) -> None:
        with pytest.raises(ValueError, match="Bus"):
            label_points(torch.zeros(1, 4), _box([0.0, 0, 0], [1.0, 1, 1], 0.0, ("Bus",)))


def _brute_force_contains(points: np.ndarray, boxes: Boxes3D) -> np.ndarray:
    """Every point against every box in numpy float64: R^T (p - c) within the half sizes and [0, h]."""
    local = np.einsum("nkj,kji->nki", points[:, None, :3] - boxes.center.numpy()[None], boxes.rotation.numpy())
    size = boxes.size.numpy()[None]
    with np.errstate(invalid="ignore"):
        inside_xy = (np.abs(local[..., 0]) <= size[..., 0] / 2) & (np.abs(local[..., 1]) <= size[..., 1] / 2)
        return inside_xy & (local[..., 2] >= 0) & (local[..., 2] <= size[..., 2])


class TestPrefilteredContains:
    """The cell prefilter never changes an answer: the same flags as testing every point against every box."""

    @staticmethod
    def _scene(seed: int, spread: float = 40.0) -> tuple[torch.Tensor, Boxes3D]:
        gen = torch.Generator().manual_seed(seed)
        k = 12
        center = (torch.rand(k, 3, generator=gen, dtype=torch.float64) - 0.5) * torch.tensor([spread, spread, 2.0])
        size = torch.rand(k, 3, generator=gen, dtype=torch.float64) * 4 + 0.3
        angles = [(torch.rand(k, generator=gen, dtype=torch.float64) - 0.5) * s for s in (0.4, 0.4, 6.3)]
        boxes = Boxes3D.from_euler(center, size, *angles, ["Car", "Pedestrian", "Cyclist"] * (k // 3))
        # Points spread over the scene, plus points exactly on the faces and corners (the boundary is inside).
        scattered = (torch.rand(20000, 3, generator=gen, dtype=torch.float64) - 0.5) * torch.tensor([1.2, 1.2, 0.3])
        scattered = scattered * spread
        on_faces = boxes.corners().reshape(-1, 3)
        points = torch.cat([scattered, on_faces, boxes.center]).float()
        return torch.cat([points, torch.zeros(len(points), 1)], 1), boxes

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_same_flags_as_every_point_against_every_box(self, seed: int) -> None:
        points, boxes = self._scene(seed)
        got = boxes.contains(points).numpy()
        expected = _brute_force_contains(points.numpy().astype(np.float64), boxes)
        assert expected.sum() > 100  # the scene does put points in boxes
        np.testing.assert_array_equal(got, expected)

    def test_labels_match_the_brute_force_painting(self) -> None:
        points, boxes = self._scene(3)
        inside = _brute_force_contains(points.numpy().astype(np.float64), boxes)
        volume = boxes.volume().numpy()
        classes = [KITTI_CLASS_MAP[t] for t in boxes.types]
        expected = np.zeros(len(points), dtype=np.int64)
        for n in np.flatnonzero(inside.any(1)):
            held = np.flatnonzero(inside[n])
            expected[n] = classes[held[np.argmin(volume[held])]]  # the smallest box holding the point
        assert len(set(expected.tolist())) == 4  # background and all three classes occur
        assert label_points(points, boxes).tolist() == expected.tolist()

    def test_non_finite_and_absurd_points(self) -> None:
        points, boxes = self._scene(4)
        points[:4, 0] = torch.tensor([float("nan"), float("inf"), -float("inf"), 1e30])
        points[4, 1] = float("nan")
        got = boxes.contains(points)
        assert not bool(got[:5].any())
        np.testing.assert_array_equal(got.numpy()[5:], _brute_force_contains(points[5:].double().numpy(), boxes))

    @pytest.mark.parametrize("spread", [1500.0, 5000.0])  # a large table / every point a candidate
    def test_boxes_kilometres_apart(self, spread: float) -> None:
        points, boxes = self._scene(5, spread=spread)
        np.testing.assert_array_equal(
            boxes.contains(points).numpy(), _brute_force_contains(points.double().numpy(), boxes)
        )


class TestBoxValidation:
    @pytest.mark.parametrize(
        "dims",
        ["nan 1.6 3.9", "1.5 -1.6 3.9", "1.5 1.6 0", "-1 -1 -1", "1.5 inf 3.9"],
    )
    def test_bad_size_names_file_and_line(self, dims: str) -> None:
        text = f"Car 0 0 0 1 2 3 4 1.5 1.6 3.9 1 2 10 0.1\nPedestrian 0 0 0 1 2 3 4 {dims} 1 2 10 0.1\n"
        with pytest.raises(ValueError, match=r"lab\.txt, line 2: box dimensions .* finite and > 0"):
            parse_kitti_labels(text, source="lab.txt")

    def test_bad_location_or_rotation(self) -> None:
        for line in ("Car 0 0 0 1 2 3 4 1.5 1.6 3.9 nan 2 10 0.1", "Car 0 0 0 1 2 3 4 1.5 1.6 3.9 1 2 10 inf"):
            with pytest.raises(ValueError, match=r"lab\.txt, line 1: box location and rotation_y must be finite"):
                parse_kitti_labels(line, source="lab.txt")

    def test_dontcare_keeps_its_placeholder_box(self) -> None:
        (label,) = parse_kitti_labels("DontCare -1 -1 -10 1 2 3 4 -1 -1 -1 -1000 -1000 -1000 -10\n")
        assert not label.has_box

    def test_read_names_the_file(self, tmp_path) -> None:
        path = tmp_path / "000003.txt"
        path.write_text("Car 0 0 0 1 2 3 4 1.5 nan 3.9 1 2 10 0.1\n")
        with pytest.raises(ValueError, match=r"000003\.txt, line 1"):
            read_kitti_labels(path)

    def test_boxes3d_refuses_degenerate_boxes(self) -> None:
        with pytest.raises(ValueError, match=r"box 0 \(Car\) must have a finite size > 0"):
            _box([0.0, 0, 0], [float("nan"), 1, 1], 0.0)
        with pytest.raises(ValueError, match="box 0"):
            _box([0.0, 0, 0], [1.0, 0.0, 1], 0.0)
        with pytest.raises(ValueError, match="finite centre"):
            _box([float("inf"), 0, 0], [1.0, 1, 1], 0.0)
