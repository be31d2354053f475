"""KittiObjectDataset on the two bundled real frames: labels from boxes, schema, correspondences, bad input."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial import Delaunay

from fuseseg.data import IGNORE_INDEX, KittiObjectDataset, collate
from fuseseg.data.boxes import map_classes, read_kitti_labels
from fuseseg.data.sample import Sample, validate_sample


@pytest.fixture(scope="module")
def dataset(kitti_root: Path) -> KittiObjectDataset:
    return KittiObjectDataset(kitti_root)


@pytest.fixture(scope="module")
def frames(dataset: KittiObjectDataset) -> list[Sample]:
    return [dataset[0], dataset[1]]


def _read_calib(path: Path) -> dict[str, np.ndarray]:
    """Independent reader of a KITTI object calib file (the test's own, not the library's)."""
    out = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            key, values = line.split(":", 1)
            out[key] = np.array(values.split(), dtype=np.float64)
    return out


def _camera_box_corners(h: float, w: float, length: float, loc, ry: float) -> np.ndarray:
    """(8, 3) corners in rectified camera coordinates, as the KITTI devkit's compute_box_3d."""
    half = length / 2
    x = [half, half, -half, -half, half, half, -half, -half]
    y = [0, 0, 0, 0, -h, -h, -h, -h]
    z = [w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2]
    rot = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
    return (rot @ np.array([x, y, z])).T + np.asarray(loc)


def _points_in_camera_box(kitti_root: Path, frame: str, points: np.ndarray, margin: float) -> list[np.ndarray]:
    """Per label with a 3D box: (N,) bool, point inside the box grown by ``margin`` metres (scipy hull test)."""
    calib = _read_calib(kitti_root / "training" / "calib" / f"{frame}.txt")
    tr = np.vstack([calib["Tr_velo_to_cam"].reshape(3, 4), [0, 0, 0, 1]])
    r0 = np.eye(4)
    r0[:3, :3] = calib["R0_rect"].reshape(3, 3)
    rect = (r0 @ tr @ np.c_[points[:, :3], np.ones(len(points))].T).T[:, :3]
    inside = []
    for lab in read_kitti_labels(kitti_root / "training" / "label_2" / f"{frame}.txt"):
        if not lab.has_box:
            continue
        h, w, length = (d + 2 * margin for d in lab.dimensions)
        loc = np.array(lab.location) + np.array([0, margin, 0])  # grow the bottom face down by the margin too
        corners = _camera_box_corners(h, w, length, loc, lab.rotation_y)
        inside.append(Delaunay(corners).find_simplex(rect) >= 0)
    return inside


class TestRealFrames:
    def test_schema(self, frames: list[Sample]) -> None:
        for s in frames:
            validate_sample(s)
            assert s["range_image"].shape == (5, 64, 512)
            assert float(s["image"].min()) >= 0.0 and float(s["image"].max()) <= 1.0
        # KITTI's image sizes vary: the bundled frames are 1224 x 370 and 1242 x 375.
        assert [tuple(s["image"].shape) for s in frames] == [(3, 370, 1224), (3, 375, 1242)]
        assert [s["name"] for s in frames] == ["000000", "000001"]

    def test_fill_and_correspondence_counts(self, frames: list[Sample]) -> None:
        filled = [s["mask"].float().mean().item() for s in frames]
        corr = [int(s["corr_mask"].sum()) for s in frames]
        print(f"filled pixels {filled}, correspondences {corr}")
        assert filled == pytest.approx([0.895, 0.857], abs=0.002)  # paper: 89.5 % / 85.7 %
        assert 17_000 < corr[0] < 20_000 and 16_500 < corr[1] < 18_500
        assert all(bool(s["corr_mask"].all()) for s in frames)

    def test_pedestrian_of_frame_0(self, frames: list[Sample]) -> None:
        s = frames[0]
        points = int((s["point_labels"] == 2).sum())
        pixels = int((s["labels"] == 2).sum())
        print(f"frame 000000 pedestrian: {points} labelled points, {pixels} labelled pixels")
        # A 1.89 x 0.48 x 1.20 m pedestrian 8.9 m ahead: ~30 beams x ~15 columns of returns on its front.
        assert 250 <= points <= 600 and 250 <= pixels <= points
        assert set(s["point_labels"].unique().tolist()) == {0, 2}

    def test_frame_1_mapping(self, kitti_root: Path, dataset: KittiObjectDataset, frames: list[Sample]) -> None:
        labels = read_kitti_labels(kitti_root / "training" / "label_2" / "000001.txt")
        types = [lab.type for lab in labels]
        assert types == ["Truck", "Car", "Cyclist"] + ["DontCare"] * 4
        assert map_classes(types).tolist() == [0, 1, 3, 0, 0, 0, 0]
        boxes = dataset.boxes(1)
        assert boxes.types == ("Truck", "Car", "Cyclist")  # DontCare has no 3D box
        s = frames[1]
        inside = boxes.contains(s["points"])
        per_box = [s["point_labels"][inside[:, k]].tolist() for k in range(3)]
        print(f"frame 000001 points in Truck / Car / Cyclist boxes: {[len(p) for p in per_box]}")
        assert per_box[0] and set(per_box[0]) == {0}  # the truck is background
        assert per_box[1] and set(per_box[1]) == {1}
        assert per_box[2] and set(per_box[2]) == {3}
        assert int((s["point_labels"] > 0).sum()) == len(per_box[1]) + len(per_box[2])

    def test_other_types_and_custom_map(self, kitti_copy: Path) -> None:
        path = kitti_copy / "training" / "label_2" / "000001.txt"
        text = re.sub(r"^Car ", "Van ", path.read_text(), flags=re.M)  # not the "Care" of DontCare
        text = text.replace("Truck", "Misc").replace("Cyclist", "Person_sitting")
        path.write_text(text)
        s = KittiObjectDataset(kitti_copy, ["000001"])[0]
        boxes = KittiObjectDataset(kitti_copy, ["000001"]).boxes(0)
        inside = boxes.contains(s["points"])
        assert [set(s["point_labels"][inside[:, k]].tolist()) for k in range(3)] == [{0}, {1}, {2}]
        custom = {"Misc": 1, "Van": 0, "Person_sitting": 3, "DontCare": 0}
        s = KittiObjectDataset(kitti_copy, ["000001"], class_map=custom)[0]
        assert [set(s["point_labels"][inside[:, k]].tolist()) for k in range(3)] == [{1}, {0}, {3}]

    @pytest.mark.parametrize("index", [0, 1])
    def test_labelled_points_lie_in_their_box(self, kitti_root: Path, frames: list[Sample], index: int) -> None:
        s = frames[index]
        points = s["points"].numpy().astype(np.float64)
        grown = _points_in_camera_box(kitti_root, s["name"], points, margin=1e-3)
        shrunk = _points_in_camera_box(kitti_root, s["name"], points, margin=-1e-3)
        labels = read_kitti_labels(kitti_root / "training" / "label_2" / f"{s['name']}.txt")
        classes = map_classes([lab.type for lab in labels if lab.has_box]).numpy()
        point_labels = s["point_labels"].numpy()
        in_any_grown = np.zeros(len(points), dtype=bool)
        for k, cls in enumerate(classes):
            in_any_grown |= grown[k]
            if cls > 0:
                assert np.all(point_labels[shrunk[k]] == cls)  # well inside -> labelled with the box's class
        assert np.all(in_any_grown[point_labels > 0])  # every labelled point lies in a box

    def test_pixel_maps_and_labels_agree(self, frames: list[Sample]) -> None:
        for s in frames:
            mask, index = s["mask"], s["index"]
            assert torch.equal(index >= 0, mask)
            assert torch.equal(s["labels"][mask], s["point_labels"][index[mask]])
            shown = index[mask]
            assert torch.equal(s["point_pixel"][shown], torch.nonzero(mask))
            xyz = s["range_image"][:3][:, mask].T
            assert torch.equal(xyz, s["points"][shown, :3])
            assert torch.allclose(s["range_image"][3][mask], xyz.norm(dim=1))
            assert torch.equal(s["range_image"][4][mask], s["points"][shown, 3])

    def test_correspondences_follow_the_projection(self, frames: list[Sample]) -> None:
        for s in frames:
            cols = torch.floor(s["corr_range_xy"][:, 0]).long()
            rows = torch.floor(s["corr_range_xy"][:, 1]).long()
            xyz = s["points"][s["index"][rows, cols], :3].double()
            homo = torch.cat([xyz, torch.ones(len(xyz), 1, dtype=torch.float64)], 1) @ s["calibration"].T
            expected = homo[:, :2] / homo[:, 2:] + 0.5
            assert torch.allclose(s["corr_image_xy"].double(), expected, atol=1e-3)
            assert bool((homo[:, 2] > 0).all())
            xy = s["corr_image_xy"]
            size = torch.tensor([s["image"].shape[2], s["image"].shape[1]], dtype=torch.float32)
            assert bool(((xy >= 0) & (xy < size)).all())
            linear = rows * 512 + cols
            assert bool((linear[1:] > linear[:-1]).all())  # row-major, one per pixel

    def test_image_is_rgb(self, kitti_root: Path, frames: list[Sample]) -> None:
        bgr = cv2.imread(str(kitti_root / "training" / "image_2" / "000000.png"))
        assert torch.equal(frames[0]["image"][0], torch.from_numpy(bgr[:, :, 2]).float() / 255)

    def test_collate_real_frames_feeds_a_model(self, frames: list[Sample]) -> None:
        batch = collate(frames)
        assert batch["image_size"].tolist() == [[370, 1224], [375, 1242]]  # the smaller one is padded
        m = batch["corr_mask"].shape[1]
        assert m == max(int(s["corr_mask"].shape[0]) for s in frames)
        assert batch["corr_mask"].sum(1).tolist() == [int(s["corr_mask"].shape[0]) for s in frames]
        assert batch["points"].shape[1] == max(s["points"].shape[0] for s in frames)

        def forward(range_image, mask, image=None, corr_range_xy=None, corr_image_xy=None, corr_mask=None):
            # The models' contract: shapes and dtypes only.
            b = range_image.shape[0]
            assert range_image.shape == (b, 5, 64, 512) and mask.shape == (b, 64, 512)
            assert image.shape == (b, 3, 375, 1242) and corr_range_xy.shape == corr_image_xy.shape == (b, m, 2)
            assert corr_mask.shape == (b, m) and corr_mask.dtype == torch.bool
            return torch.zeros(b, 4, 64, 512)

        from fuseseg.data import MODEL_INPUT_KEYS

        assert forward(**{k: batch[k] for k in MODEL_INPUT_KEYS}).shape == (2, 4, 64, 512)


class TestSelection:
    def test_frames_by_number_and_order(self, kitti_root: Path) -> None:
        data = KittiObjectDataset(kitti_root, frames=[1, "0"])
        assert data.frames == ["000001", "000000"] and len(data) == 2
        assert data[-1]["name"] == "000000"
        with pytest.raises(IndexError):
            data[2]

    def test_bad_frame_names(self, kitti_root: Path) -> None:
        with pytest.raises(ValueError, match="frame names"):
            KittiObjectDataset(kitti_root, frames=["frame_a"])
        with pytest.raises(ValueError, match="empty"):
            KittiObjectDataset(kitti_root, frames=[])

    def test_testing_split_without_labels(self, tmp_path: Path, kitti_root: Path) -> None:
        base = tmp_path / "testing"
        for sub in ("velodyne", "image_2", "calib"):
            shutil.copytree(kitti_root / "training" / sub, base / sub)
        s = KittiObjectDataset(tmp_path, ["000000"], split="testing")[0]
        assert bool((s["point_labels"] == IGNORE_INDEX).all())
        assert bool((s["labels"] == IGNORE_INDEX).all())


class TestBadInput:
    def test_missing_root_and_files(self, tmp_path: Path, kitti_copy: Path) -> None:
        with pytest.raises(FileNotFoundError, match=r"nowhere.training"):
            KittiObjectDataset(tmp_path / "nowhere")
        (kitti_copy / "training" / "label_2" / "000001.txt").unlink()
        with pytest.raises(FileNotFoundError, match=r"label_2.000001\.txt"):
            KittiObjectDataset(kitti_copy)
        KittiObjectDataset(kitti_copy, ["000000"])  # the other frame is complete

    def test_truncated_sweep(self, kitti_copy: Path) -> None:
        path = kitti_copy / "training" / "velodyne" / "000000.bin"
        path.write_bytes(path.read_bytes()[:-6])
        with pytest.raises(ValueError, match=r"000000\.bin: 1846138 bytes is not a multiple of 16"):
            KittiObjectDataset(kitti_copy, ["000000"])[0]

    def test_nan_points_keep_indices_and_are_ignored(self, kitti_copy: Path, frames: list[Sample]) -> None:
        path = kitti_copy / "training" / "velodyne" / "000000.bin"
        points = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
        nan_rows = [0, 5000, len(points)]
        points = np.insert(points, nan_rows, np.nan, axis=0)
        points[7000, 2] = np.inf
        points.tofile(path)
        s = KittiObjectDataset(kitti_copy, ["000000"])[0]
        validate_sample(s)
        bad = torch.zeros(len(points), dtype=torch.bool)
        bad[[0, 5001, len(points) - 1, 7000]] = True
        assert s["points"].shape[0] == len(points)
        assert bool((s["point_labels"][bad] == IGNORE_INDEX).all()) and bool((s["point_pixel"][bad] == -1).all())
        assert bool((s["point_labels"][~bad] >= 0).all())
        # Indices refer to the file's rows: every shown point is the same as in the clean frame.
        clean = frames[0]
        changed = ~(s["mask"] == clean["mask"])
        assert int(changed.sum()) <= 1  # only the pixel of the inf point (dropped from its beam) may change
        same = s["mask"] & clean["mask"]
        assert torch.equal(s["points"][s["index"][same]], clean["points"][clean["index"][same]])

    def test_sweep_not_in_scan_order(self, kitti_copy: Path) -> None:
        path = kitti_copy / "training" / "velodyne" / "000000.bin"
        points = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
        np.random.default_rng(0).permutation(points).tofile(path)  # as an ego-motion corrected or shuffled sweep
        with pytest.raises(ValueError, match=r"000000\.bin: points do not look like a sweep in scan order"):
            KittiObjectDataset(kitti_copy, ["000000"])[0]

    def test_empty_sweep(self, kitti_copy: Path) -> None:
        (kitti_copy / "training" / "velodyne" / "000000.bin").write_bytes(b"")
        s = KittiObjectDataset(kitti_copy, ["000000"])[0]
        validate_sample(s)
        assert s["points"].shape == (0, 4) and not bool(s["mask"].any())
        assert s["corr_mask"].shape == (0,) and bool((s["labels"] == IGNORE_INDEX).all())
        batch = collate([s, KittiObjectDataset(kitti_copy, ["000001"])[0]])
        assert batch["points_mask"][0].sum() == 0 and batch["corr_mask"][0].sum() == 0

    def test_image_of_another_size(self, kitti_copy: Path) -> None:
        path = kitti_copy / "training" / "image_2" / "000000.png"
        image = cv2.imread(str(path))
        cv2.imwrite(str(path), cv2.resize(image, (621, 188)))
        with pytest.raises(ValueError, match=r"000000\.png: image is 188 x 621 .* principal point"):
            KittiObjectDataset(kitti_copy, ["000000"])[0]
        # A few pixels off, as KITTI's own image sizes vary, is accepted.
        cv2.imwrite(str(path), image[:365, :1216])
        assert KittiObjectDataset(kitti_copy, ["000000"])[0]["image"].shape == (3, 365, 1216)

    def test_undecodable_or_grey_image(self, kitti_copy: Path) -> None:
        path = kitti_copy / "training" / "image_2" / "000000.png"
        path.write_bytes(b"not a png")
        with pytest.raises(ValueError, match=r"000000\.png: cannot be decoded"):
            KittiObjectDataset(kitti_copy, ["000000"])[0]
        cv2.imwrite(str(path), np.zeros((375, 1242), dtype=np.uint8))
        with pytest.raises(ValueError, match="3-channel"):
            KittiObjectDataset(kitti_copy, ["000000"])[0]

    def test_unknown_class(self, kitti_copy: Path) -> None:
        path = kitti_copy / "training" / "label_2" / "000000.txt"
        path.write_text(path.read_text().replace("Pedestrian", "Robot"))
        with pytest.raises(ValueError, match=r"unknown object type\(s\) \['Robot'\] in .*label_2.000000\.txt"):
            KittiObjectDataset(kitti_copy, ["000000"])[0]
        s = KittiObjectDataset(kitti_copy, ["000000"], class_map={"Robot": 2})[0]
        assert int((s["point_labels"] == 2).sum()) > 0

    def test_malformed_label_line(self, kitti_copy: Path) -> None:
        path = kitti_copy / "training" / "label_2" / "000000.txt"
        path.write_text("Pedestrian 0.00 0 -0.20 712.40\n")
        with pytest.raises(ValueError, match=r"000000\.txt, line 1: expected 15 fields"):
            KittiObjectDataset(kitti_copy, ["000000"])[0]

    @pytest.mark.parametrize("dims", ["nan 0.48 1.20", "-1.89 0.48 1.20", "1.89 0.00 1.20"])
    def test_label_with_a_bad_box_size_is_an_error_not_a_dropped_box(self, kitti_copy: Path, dims: str) -> None:
        path = kitti_copy / "training" / "label_2" / "000000.txt"
        path.write_text(path.read_text().replace("1.89 0.48 1.20", dims))
        with pytest.raises(ValueError, match=r"label_2.000000\.txt, line 1: box dimensions \(h, w, l\)"):
            KittiObjectDataset(kitti_copy, ["000000"])[0]

    def test_an_absurd_point_leaves_the_rest_of_the_sweep_alone(self, kitti_copy: Path, frames: list[Sample]) -> None:
        path = kitti_copy / "training" / "velodyne" / "000000.bin"
        points = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
        points[5000, :3] = 1e30  # finite, so it is projected; it is in no box
        points.tofile(path)
        s, clean = KittiObjectDataset(kitti_copy, ["000000"])[0], frames[0]
        others = torch.ones(len(points), dtype=torch.bool)
        others[5000] = False
        assert torch.equal(s["point_pixel"][others], clean["point_pixel"][others])
        assert torch.equal(s["point_labels"][others], clean["point_labels"][others])
        assert int(s["point_labels"][5000]) == 0
        assert int((s["mask"] != clean["mask"]).sum()) <= 1  # at most the absurd point's own pixel

    def test_a_rejected_sweep_names_its_file(self, kitti_copy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        # Whatever the projection refuses (e.g. its beam check), the loader says which file it was.
        class Refusing:
            height, width = 64, 512

            def __call__(self, points, beam_ids=None):
                raise ValueError("65 beams, not in scan order")

        data = KittiObjectDataset(kitti_copy, ["000000"])
        monkeypatch.setattr(data, "projector", Refusing())
        with pytest.raises(ValueError, match=r"velodyne.000000\.bin: 65 beams, not in scan order"):
            data[0]

    def test_an_image_passed_as_calibration_names_the_path(self, kitti_copy: Path) -> None:
        calib = kitti_copy / "training" / "calib" / "000000.txt"
        shutil.copy(kitti_copy / "training" / "image_2" / "000000.png", calib)
        with pytest.raises(ValueError, match=r"calib.000000\.txt"):
            KittiObjectDataset(kitti_copy, ["000000"])[0]

    def test_malformed_calibration(self, kitti_copy: Path) -> None:
        path = kitti_copy / "training" / "calib" / "000000.txt"
        path.write_text("\n".join(line for line in path.read_text().splitlines() if not line.startswith("P2")))
        with pytest.raises(ValueError, match=r"calib.000000\.txt.*P2"):
            KittiObjectDataset(kitti_copy, ["000000"])[0]


def test_a_real_model_runs_on_a_mixed_batch(frames: list[Sample]) -> None:
    """A KITTI frame and a camera-less SqueezeSeg frame in one batch feed FuseSeg (the models' contract)."""
    models = pytest.importorskip("fuseseg.models")
    from fuseseg.data import MODEL_INPUT_KEYS, SqueezeSegNpyDataset
    from fuseseg_geo import samples

    batch = collate([frames[1], SqueezeSegNpyDataset(samples.squeezeseg_npy_dir())[0]])
    with pytest.warns(UserWarning, match="randomly initialised"):
        model = models.build_model("fuseseg").eval()
    with torch.no_grad():
        logits = model(**{k: batch[k] for k in MODEL_INPUT_KEYS})
    assert logits.shape == (2, 4, 64, 512) and bool(torch.isfinite(logits).all())
