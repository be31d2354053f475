"""nuScenes through mmdetection3d infos: the boxes against the annotation's own point counts, the class mapping,
the rider rule, the data set against an independent projection from the info's matrices."""

from __future__ import annotations

import copy
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from fuseseg.data.boxes import Boxes3D, label_points
from fuseseg.data.nuscenes import NUSCENES_CLASS_MAP, nuscenes_boxes, read_nuscenes_info
from fuseseg_geo import samples

INFO = samples.nuscenes_info_path()


@pytest.fixture(scope="module")
def info():
    return read_nuscenes_info(INFO)


@pytest.fixture(scope="module")
def sweep() -> np.ndarray:
    # An independent reader: the .pcd.bin layout written out (float32 x, y, z, intensity, ring).
    return np.fromfile(samples.nuscenes_lidar_path(), dtype=np.float32).reshape(-1, 5)


def _annotated_counts(frame) -> np.ndarray:
    return np.asarray([int(inst["num_lidar_pts"]) for inst in frame["instances"]])


class TestBoxes:
    def test_centre_convention_reproduces_the_annotated_point_counts(self, info, sweep) -> None:
        frame = info.frame(0)
        boxes = nuscenes_boxes(frame, info.categories)
        assert len(boxes) == 69
        counts = boxes.contains(torch.from_numpy(sweep[:, :3].copy())).sum(0).numpy()
        annotated = _annotated_counts(frame)
        assert annotated.sum() == 1009
        # nuScenes counts with its own devkit on the same sweep; boundary points differ by a few per box.
        assert (counts == annotated).sum() >= 60
        assert abs(int(counts.sum()) - int(annotated.sum())) <= 0.02 * annotated.sum()

    def test_bottom_convention_would_lose_half_the_points(self, info, sweep) -> None:
        """The other reading of z (the box bottom) misses about half of the annotated points: not the format."""
        frame = info.frame(0)
        raw = torch.tensor([inst["bbox_3d"] for inst in frame["instances"]], dtype=torch.float64)
        wrong = Boxes3D.from_yaw(raw[:, :3], raw[:, 3:6], raw[:, 6], ["x"] * raw.shape[0])
        counts = wrong.contains(torch.from_numpy(sweep[:, :3].copy())).sum(0).numpy()
        assert counts.sum() < 0.6 * _annotated_counts(frame).sum()

    def test_types_follow_the_categories(self, info) -> None:
        frame = info.frame(0)
        boxes = nuscenes_boxes(frame, info.categories)
        names = {v: k for k, v in info.categories.items()}
        expected = [names.get(int(inst["bbox_label_3d"]), "other") for inst in frame["instances"]]
        assert list(boxes.types) == expected  # the bundled bicycle carries a rider: its type stays "bicycle"
        assert boxes.types.count("other") == 1 and "bicycle" in boxes.types

    def test_a_cycle_without_rider_is_background(self, info, sweep) -> None:
        frame = copy.deepcopy(dict(info.frame(0)))
        bicycle = [i for i, inst in enumerate(frame["instances"]) if inst["bbox_label_3d"] == 5]
        assert len(bicycle) == 1
        records = [r for recs in frame["cam_instances"].values() for r in recs if r["bbox_label_3d"] == 5]
        assert [r["attr_label"] for r in records] == [0]  # cycle.with_rider
        records[0]["attr_label"] = 1  # cycle.without_rider
        boxes = nuscenes_boxes(frame, info.categories)
        assert boxes.types[bicycle[0]] == "bicycle.without_rider"
        assert NUSCENES_CLASS_MAP["bicycle.without_rider"] == 0 and NUSCENES_CLASS_MAP["bicycle"] == 3

    def test_a_cycle_no_camera_sees_is_a_cyclist(self, info) -> None:
        frame = copy.deepcopy(dict(info.frame(0)))
        frame["cam_instances"] = {}
        boxes = nuscenes_boxes(frame, info.categories)
        assert "bicycle" in boxes.types and "bicycle.without_rider" not in boxes.types

    def test_no_boxes(self, info) -> None:
        frame = dict(info.frame(0), instances=[], cam_instances={})
        assert len(nuscenes_boxes(frame, info.categories)) == 0

    def test_unknown_label_id_is_named(self, info) -> None:
        frame = copy.deepcopy(dict(info.frame(0)))
        frame["instances"][0]["bbox_label_3d"] = 42
        with pytest.raises(ValueError, match=r"bbox_label_3d \[42\]"):
            nuscenes_boxes(frame, info.categories)


class TestLabels:
    def test_every_point_takes_its_box_class(self, info, sweep) -> None:
        boxes = nuscenes_boxes(info.frame(0), info.categories)
        points = torch.from_numpy(sweep[:, :4].copy())
        labels = label_points(points, boxes, NUSCENES_CLASS_MAP).numpy()
        inside = boxes.contains(points).numpy()
        single = inside.sum(1) == 1
        expected = np.asarray([NUSCENES_CLASS_MAP[t] for t in boxes.types])[inside[single].argmax(1)]
        np.testing.assert_array_equal(labels[single], expected)
        assert (labels[inside.sum(1) == 0] == 0).all()
        counts = np.bincount(labels, minlength=4)
        assert counts[1] > 50 and counts[2] > 50 and counts[3] >= 1  # cars, pedestrians, the ridden bicycle


class TestInfoFile:
    def test_reads_the_bundled_info(self, info) -> None:
        assert len(info) == 1
        assert info.camera_names(0) == list(samples.NUSCENES_CAMERAS)
        assert info.categories["car"] == 0 and info.categories["barrier"] == 9

    def test_missing_file(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match="nuScenes info file not found"):
            read_nuscenes_info(tmp_path / "none.pkl")

    def test_not_an_info(self, tmp_path: Path) -> None:
        path = tmp_path / "x.pkl"
        path.write_bytes(pickle.dumps({"infos": []}))
        with pytest.raises(ValueError, match="metainfo, data_list"):
            read_nuscenes_info(path)
        path.write_bytes(b"not a pickle")
        with pytest.raises(ValueError, match="not a readable mmdetection3d info"):
            read_nuscenes_info(path)

    def test_frame_index_out_of_range(self, info) -> None:
        with pytest.raises(IndexError, match="out of range for the 1 frames"):
            info.frame(3)
