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
from fuseseg_geo import SensorSpec, samples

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


# ------------------------------------------------------------------------------------------------ the data set
@pytest.fixture(scope="module")
def dataset():
    from fuseseg.data.nuscenes import NuScenesInfoDataset

    return NuScenesInfoDataset(INFO)


@pytest.fixture(scope="module")
def sample(dataset):
    return dataset[0]


def _independent_counts(xyz: np.ndarray, frame) -> dict[str, int]:
    """Points in front of each camera and inside its 1600 x 900 image, from the info's matrices in numpy."""
    counts = {}
    homogeneous = np.concatenate([xyz, np.ones((xyz.shape[0], 1))], 1)
    for name, entry in frame["images"].items():
        camera = homogeneous @ np.asarray(entry["lidar2cam"], dtype=np.float64).T
        pixels = camera[:, :3] @ np.asarray(entry["cam2img"], dtype=np.float64)[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = pixels[:, 0] / pixels[:, 2] + 0.5, pixels[:, 1] / pixels[:, 2] + 0.5
        counts[name] = int(((camera[:, 2] > 0) & (u >= 0) & (u < 1600) & (v >= 0) & (v < 900)).sum())
    return counts


class TestDataset:
    def test_shapes_and_cameras(self, dataset, sample) -> None:
        k = len(samples.NUSCENES_CAMERAS)
        assert dataset.camera_names(0) == list(samples.NUSCENES_CAMERAS)
        assert tuple(sample["range_image"].shape) == (5, 32, 1024)
        assert tuple(sample["image"].shape) == (k, 3, 900, 1600)
        assert sample["image_size"].tolist() == [[900, 1600]] * k
        m = sample["corr_mask"].shape[1]
        for key, shape in (("corr_range_xy", (k, m, 2)), ("corr_image_xy", (k, m, 2)), ("corr_depth", (k, m)),
                           ("corr_range", (k, m)), ("focal_px", (k,)), ("calibration", (k, 3, 4))):  # fmt: skip
            assert tuple(sample[key].shape) == shape, key
        assert sample["points"].shape == (34688, 4) and sample["point_labels"].shape == (34688,)

    def test_correspondence_counts_agree_with_an_independent_projection(self, info, sample) -> None:
        """Per camera, the range pixels it sees: the sample's count equals a numpy projection of the pixels' points
        with the info's cam2img / lidar2cam."""
        mask = sample["mask"]
        xyz = sample["range_image"][:3].permute(1, 2, 0)[mask].double().numpy()
        expected = _independent_counts(xyz, info.frame(0))
        got = dict(zip(samples.NUSCENES_CAMERAS, sample["corr_mask"].sum(1).tolist()))
        assert got == expected
        assert all(count > 1000 for count in got.values())
        # Neighbouring cameras overlap: some pixels are seen twice, none more than twice.
        seen = torch.zeros(mask.shape, dtype=torch.int64)
        for k in range(len(got)):
            cols, rows = sample["corr_range_xy"][k][sample["corr_mask"][k]].floor().long().unbind(-1)
            seen[rows, cols] += 1
        assert int(seen.max()) == 2 and int((seen == 2).sum()) > 0

    def test_image_positions_are_the_projection(self, info, sample) -> None:
        frame = info.frame(0)
        for k, name in enumerate(samples.NUSCENES_CAMERAS):
            used = sample["corr_mask"][k]
            cols, rows = sample["corr_range_xy"][k][used].floor().long().unbind(-1)
            xyz = sample["range_image"][:3, rows, cols].T.double().numpy()
            entry = frame["images"][name]
            camera = np.concatenate([xyz, np.ones((xyz.shape[0], 1))], 1) @ np.asarray(entry["lidar2cam"]).T
            pixels = camera[:, :3] @ np.asarray(entry["cam2img"])[:3, :3].T
            uv = pixels[:, :2] / pixels[:, 2:] + 0.5
            np.testing.assert_allclose(sample["corr_image_xy"][k][used].numpy(), uv, atol=2e-3)
            np.testing.assert_allclose(sample["corr_depth"][k][used].numpy(), camera[:, 2], rtol=1e-5)
            np.testing.assert_allclose(sample["corr_range"][k][used].numpy(), np.linalg.norm(xyz, axis=1), rtol=1e-5)
            assert float(sample["focal_px"][k]) == pytest.approx(entry["cam2img"][0][0])

    def test_rows_are_the_rings_top_beam_first(self, sweep, sample) -> None:
        """Row r holds ring 31 - r (nuScenes' ring 0 is its lowest beam): elevations fall row by row."""
        index, mask = sample["index"], sample["mask"]
        rows = torch.arange(32)[:, None].expand(-1, mask.shape[1])
        np.testing.assert_array_equal(sweep[index[mask].numpy(), 4], 31 - rows[mask].numpy())
        xyz = sample["range_image"][:3]
        elevation = torch.atan2(xyz[2], xyz[:2].norm(dim=0)).rad2deg()
        medians = torch.stack([elevation[r][mask[r]].median() for r in range(32)])
        assert bool((medians[1:] < medians[:-1]).all())
        table = torch.tensor(SensorSpec.nuscenes().inclinations_deg)  # +10.67 .. -30.67 deg, top row first
        assert float((medians - table).abs().max()) < 1.0
        assert 0.75 < float(mask.float().mean()) < 0.95  # the fill fraction of the 32 x 1024 image

    def test_labels_are_the_boxes(self, info, sweep, sample) -> None:
        boxes = nuscenes_boxes(info.frame(0), info.categories)
        expected = label_points(torch.from_numpy(sweep[:, :4].copy()), boxes, NUSCENES_CLASS_MAP)
        assert torch.equal(sample["point_labels"], expected)
        mask = sample["mask"]
        assert torch.equal(sample["labels"][mask], expected[sample["index"][mask]])
        assert bool((sample["labels"][~mask] == -1).all())

    def test_image_scale_scales_the_correspondences(self, sample) -> None:
        from fuseseg.data.nuscenes import NuScenesInfoDataset

        small = NuScenesInfoDataset(INFO, image_scale=0.25)[0]
        assert tuple(small["image"].shape[-2:]) == (225, 400)
        # The same pixels are seen (up to the image's last quarter pixel), at a quarter of the positions.
        assert torch.equal(small["corr_range_xy"][0][small["corr_mask"][0]][:100],
                           sample["corr_range_xy"][0][sample["corr_mask"][0]][:100])  # fmt: skip
        ratio = small["corr_image_xy"][0][:100] / sample["corr_image_xy"][0][:100]
        torch.testing.assert_close(ratio, torch.full_like(ratio, 0.25), rtol=1e-4, atol=1e-4)
        assert float(small["focal_px"][0]) == pytest.approx(0.25 * float(sample["focal_px"][0]), rel=1e-6)

    def test_a_subset_of_cameras_in_the_order_given(self, sample) -> None:
        from fuseseg.data.nuscenes import NuScenesInfoDataset

        data = NuScenesInfoDataset(INFO, cameras=["CAM_BACK", "CAM_FRONT"], image_scale=0.25)
        two = data[0]
        assert data.camera_names(0) == ["CAM_BACK", "CAM_FRONT"] and two["image"].shape[0] == 2
        full = dict(zip(samples.NUSCENES_CAMERAS, sample["corr_mask"].sum(1).tolist()))
        assert two["corr_mask"].sum(1).tolist() == [full["CAM_BACK"], full["CAM_FRONT"]]

    def test_collate(self, sample) -> None:
        from fuseseg.data import collate

        batch = collate([sample, sample])
        k, m = sample["corr_mask"].shape
        assert tuple(batch["image"].shape) == (2, k, 3, 900, 1600)
        assert tuple(batch["corr_range_xy"].shape) == (2, k, m, 2) and tuple(batch["focal_px"].shape) == (2, k)
        assert tuple(batch["image_size"].shape) == (2, k, 2)
        assert torch.equal(batch["corr_mask"][1], sample["corr_mask"])

    def test_single_camera_is_a_plain_sample(self, sample) -> None:
        from fuseseg.data import validate_sample
        from fuseseg.data.rig_sample import single_camera

        front = single_camera(sample, 0)
        validate_sample(front)
        assert front["corr_mask"].all() and front["corr_mask"].shape[0] == int(sample["corr_mask"][0].sum())

    def test_bad_input(self, tmp_path: Path) -> None:
        from fuseseg.data.nuscenes import NuScenesInfoDataset

        with pytest.raises(ValueError, match=r"cameras \['CAM_TOP'\] are not in frame 0"):
            NuScenesInfoDataset(INFO, cameras=["CAM_TOP"])
        with pytest.raises(IndexError, match="out of range"):
            NuScenesInfoDataset(INFO, frames=[1])
        (tmp_path / INFO.name).write_bytes(INFO.read_bytes())  # the info without its sweep and images
        with pytest.raises(FileNotFoundError, match="7 nuScenes file"):
            NuScenesInfoDataset(tmp_path / INFO.name)


def test_a_table_with_many_more_beams_than_rings_is_refused() -> None:
    """32 rings through an 80-beam table (rings numbered from the bottom): rows in order, but most stay empty."""
    from fuseseg.data.nuscenes import NuScenesInfoDataset

    table = SensorSpec("80 beams", tuple(np.linspace(15.0, -35.0, 80)), (0.0,) * 80, tuple(range(79, -1, -1)))
    with pytest.raises(ValueError, match=r"LIDAR_TOP.*only 32 of '80 beams''s 80 rows hold points"):
        NuScenesInfoDataset(INFO, sensor=table, image_scale=0.1)[0]


@pytest.fixture(scope="module")
def parts():
    """The bundled frame's data set, rig and random images at a tenth of the size."""
    from fuseseg.data.nuscenes import NuScenesInfoDataset

    data = NuScenesInfoDataset(INFO, image_scale=0.1, range_width=256)
    rig = data.rig(0, [(900, 1600)] * 6)
    return data, rig, [torch.rand(3, *camera.image_size) for camera in rig]


class TestRigSample:
    """build_rig_sample's degenerate but legal input, and bad input."""

    def test_an_empty_sweep(self, parts) -> None:
        from fuseseg.data import collate
        from fuseseg.data.rig_sample import build_rig_sample

        data, rig, images = parts
        none = torch.zeros(0, dtype=torch.int64)
        projector = data.projector
        empty = build_rig_sample(torch.zeros(0, 4), none, images, rig, projector=projector, name="e", beam_ids=none)
        assert not empty["mask"].any() and tuple(empty["corr_mask"].shape) == (6, 0)
        batch = collate([empty])
        assert tuple(batch["corr_mask"].shape) == (1, 6, 1) and not batch["corr_mask"].any()

    def test_non_finite_points_keep_their_place(self, parts, sweep) -> None:
        from fuseseg.data.rig_sample import build_rig_sample

        data, rig, images = parts
        points = torch.from_numpy(sweep[:, :4].copy())
        points[5] = float("nan")
        labels = torch.ones(points.shape[0], dtype=torch.int64)
        sample = build_rig_sample(points, labels, images, rig, projector=data.projector, name="nan",
                                  beam_ids=torch.from_numpy(sweep[:, 4].astype(np.int64)))  # fmt: skip
        assert sample["points"].shape[0] == points.shape[0] and sample["point_labels"][5] == -1
        assert sample["point_pixel"][5].tolist() == [-1, -1] and bool((sample["index"] != 5).all())

    def test_bad_input(self, parts) -> None:
        from fuseseg.data.rig_sample import build_rig_sample

        data, rig, images = parts
        points, labels = torch.zeros(3, 4), torch.zeros(3, dtype=torch.int64)
        with pytest.raises(ValueError, match="one image per camera"):
            build_rig_sample(points, labels, images[:5], rig, projector=data.projector, name="f")
        wrong = [torch.rand(3, 10, 10), *images[1:]]
        with pytest.raises(ValueError, match="image 0 of f is 10 x 10"):
            build_rig_sample(points, labels, wrong, rig, projector=data.projector, name="f")
        with pytest.raises(ValueError, match="Invalid shape for point_labels"):
            build_rig_sample(points, labels[:2], images, rig, projector=data.projector, name="f")


def test_the_data_sets_rig_is_the_infos(dataset) -> None:
    """The cameras the data set builds from the frame equal CameraRig.from_nuscenes_info's (another reader)."""
    from fuseseg_geo import CameraRig

    mine, reference = dataset.rig(0), CameraRig.from_nuscenes_info(INFO)
    assert mine.names == reference.names
    torch.testing.assert_close(mine.intrinsics, reference.intrinsics)
    torch.testing.assert_close(mine.lidar_to_camera, reference.lidar_to_camera)
    assert mine.image_sizes == reference.image_sizes == [(900, 1600)] * 6


def test_sensor_fit_on_the_bundled_frame() -> None:
    # The fitted heights of the lower rings are unresolved on this sweep (flat ground), so the fit falls back to
    # a table without heights, and says so: its range image is the one of that table.
    from fuseseg.config import load_config
    from fuseseg.data import nuscenes

    (frame,) = nuscenes.nuscenes_frames(INFO, index=0)
    data = load_config(overrides=["data.source=nuscenes_info", "data.sensor=fit", "data.range_width=256"]).data
    with pytest.warns(UserWarning, match="fitted without heights"):
        sample = frame.read_sample(data)
    points, ring = nuscenes.read_ring_sweep(frame.velodyne)
    table = SensorSpec.fit(points, ring, fit_heights=False)
    expected = nuscenes.NuScenesInfoDataset(
        INFO, frames=[0], sensor=table, range_width=256, fov_deg=tuple(data.fov_deg),
        image_scale=data.image_scale, azimuth_origin_deg=nuscenes.NUSCENES_AZIMUTH_ORIGIN_DEG,
    )[0]  # fmt: skip
    assert torch.equal(sample["range_image"], expected["range_image"])


def test_an_infer_frame_reads_its_info_once_and_its_sweep_once(monkeypatch: pytest.MonkeyPatch) -> None:
    from fuseseg.config import load_config
    from fuseseg.data import nuscenes

    reads: list[str] = []
    real_info, real_sweep = nuscenes.read_nuscenes_info, nuscenes.read_ring_sweep
    monkeypatch.setattr(nuscenes, "read_nuscenes_info", lambda path: reads.append("info") or real_info(path))
    monkeypatch.setattr(nuscenes, "read_ring_sweep", lambda path: reads.append("sweep") or real_sweep(path))
    # data.sensor=fit fits a table to the sweep first; the fit returns the preset here: what is counted is how
    # often the files are read.
    fitted: list[int] = []
    monkeypatch.setattr(
        nuscenes.SensorSpec, "fit", lambda points, ring, name: fitted.append(len(points)) or SensorSpec.nuscenes()
    )
    (frame,) = nuscenes.nuscenes_frames(INFO, index=0)
    data = load_config(overrides=["data.source=nuscenes_info", "data.sensor=fit", "data.range_width=256"]).data
    sample = frame.read_sample(data)
    assert reads == ["info", "sweep"] and len(fitted) == 1
    expected = nuscenes.NuScenesInfoDataset(
        INFO, frames=[0], sensor=SensorSpec.nuscenes(), range_width=256, fov_deg=tuple(data.fov_deg),
        image_scale=data.image_scale, azimuth_origin_deg=nuscenes.NUSCENES_AZIMUTH_ORIGIN_DEG,
    )[0]  # fmt: skip
    for key in ("range_image", "labels", "corr_image_xy", "corr_range_xy"):
        assert torch.equal(sample[key], expected[key]), key
