"""The application on rigs that are not KITTI: train on nuScenes infos, infer on the nuScenes frame (six cameras) and
on an OpenCalib frame (one distorted camera) through the command line; the sensor comes from the configuration."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from fuseseg.cli import main
from fuseseg.config import SENSOR_PRESETS, ConfigError, load_config
from fuseseg.engine.checkpoint import load_checkpoint
from fuseseg_geo import SensorSpec, read_point_cloud, samples

INFO = samples.nuscenes_info_path()
NUSCENES = ["--set", "data.sensor=nuscenes", "--set", "data.range_width=512", "--set", "data.fov_deg=[-180, 180]",
            "--set", "data.image_scale=0.2"]  # fmt: skip


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _labels(folder: Path) -> tuple[Path, np.ndarray]:
    (path,) = folder.glob("*.label.npy")
    return path, np.load(path)


def test_sensor_presets_are_sensorspecs() -> None:
    """data.sensor's presets are SensorSpec constructors (config.py does not import torch to check it)."""
    for name in SENSOR_PRESETS:
        spec = getattr(SensorSpec, name)()
        assert isinstance(spec, SensorSpec) and spec.num_beams in (16, 32, 64)
    assert SensorSpec.nuscenes().num_beams == 32


def test_sensor_configuration_errors() -> None:
    with pytest.raises(ConfigError, match="'hdl32' is not one of"):
        load_config(overrides=["data.sensor=hdl32"])
    with pytest.raises(ConfigError, match="inclinations_deg and heights_m"):
        load_config(overrides=["data.sensor={inclinations_deg: [1, 0]}"])
    table = load_config(overrides=["data.sensor={name: two, inclinations_deg: [1, 0], heights_m: [0, 0]}"])
    assert table.data.sensor["name"] == "two"


def test_kitti_projector_follows_the_sensor() -> None:
    """The default sensor gives the KITTI range image as before; another table changes its height."""
    from fuseseg.engine.data import source_dataset

    base = {"data": {"source": "kitti-object", "root": str(samples.kitti_object_root()), "train_split": "all"}}
    sample = source_dataset(load_config(base=base).data, "train")[0]
    assert tuple(sample["range_image"].shape) == (5, 64, 512)
    with pytest.raises(ValueError, match="needs a ring column"):
        source_dataset(load_config(base=base, overrides=["data.sensor=fit"]).data, "train")


@pytest.mark.slow
def test_infer_on_the_nuscenes_frame(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "pred"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["infer", "--nuscenes-info", str(INFO), "--variant", "fuseseg", *NUSCENES, "--out", str(out)]) == 0
    path, labels = _labels(out)
    sweep = read_point_cloud(samples.nuscenes_lidar_path())
    assert labels.dtype == np.int64 and labels.shape == sweep["x"].shape  # one label per point of the sweep
    assert set(np.unique(labels)) <= {0, 1, 2, 3}
    assert path.name == samples.nuscenes_lidar_path().name.removesuffix(".pcd.bin") + ".label.npy"
    assert "34688 points" in capsys.readouterr().out
    assert (out / path.name.replace(".label.npy", ".image.png")).stat().st_size > 0


def test_infer_names_the_sensor_that_does_not_fit(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """nuScenes' 32 rings through the default KITTI table: refused, with the remedy."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["infer", "--nuscenes-info", str(INFO), "--variant", "sqseg", "--out", str(tmp_path)]) != 0
    err = capsys.readouterr().err
    assert "HDL-64E" in err and "is data.sensor this LiDAR?" in err and not list(tmp_path.glob("*.npy"))
    assert main(["infer", "--nuscenes-info", str(INFO), "--variant", "sqseg", "--set", "model.crf=false"]) != 0
    assert "data settings only" in capsys.readouterr().err


@pytest.mark.slow
def test_infer_on_an_opencalib_frame(tmp_path: Path) -> None:
    folder = samples.opencalib_frame_dir("2")
    out = tmp_path / "pred"
    args = ["--variant", "fuseseg", "--set", "data.sensor=fit", "--set", "data.image_scale=0.25", "--out", str(out)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["infer", "--input", str(folder), *args]) == 0
        path, labels = _labels(out)
        assert path.name == "2.label.npy"
        assert labels.shape == read_point_cloud(folder / "calib.pcd")["x"].shape
        # the same frame given file by file
        files = ["--velodyne", str(folder / "calib.pcd"), "--image", str(folder / "calib.jpg"),
                 "--calib", str(folder / "calib.txt")]  # fmt: skip
        assert main(["infer", *files, *args[:-1], str(tmp_path / "files")]) == 0
    assert np.array_equal(np.load(tmp_path / "files" / "2.label.npy"), labels)


@pytest.mark.slow
def test_train_on_nuscenes_infos_then_infer(tmp_path: Path) -> None:
    run = tmp_path / "run"
    sets = [*NUSCENES, "--set", "data.source=nuscenes_info", "--set", f"data.train_split={INFO}",
            "--set", f"data.val_split={INFO}", "--set", "data.augment=false", "--set", "model.crf=false",
            "--set", "train.steps=2", "--set", "train.batch_size=1", "--set", "eval.batch_size=1",
            "--set", "train.progress=false", "--set", "train.threads=1"]  # fmt: skip
    assert main(["train", *sets, "--out-dir", str(run)]) == 0
    ckpt = load_checkpoint(run / "last.pt")
    assert ckpt["step"] == 2 and ckpt["config"]["data"]["sensor"] == "nuscenes"
    assert main(["evaluate", "--checkpoint", str(run / "last.pt"), "--out", str(tmp_path / "eval")]) == 0
    result = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert result["rows"][0]["frames"] == 1 and set(result["rows"][0]["iou"]) >= {"car", "pedestrian", "cyclist"}
    # only the pixels some camera sees
    out = tmp_path / "eval_in_image"
    assert main(["evaluate", "--checkpoint", str(run / "last.pt"), "--only-in-image", "--out", str(out)]) == 0
    assert json.loads((out / "eval.json").read_text())["rows"][0]["frames"] == 1
    # the checkpoint remembers the rig's data settings: infer needs no --set
    assert main(["infer", "--nuscenes-info", str(INFO), "--checkpoint", str(run / "last.pt"),
                 "--out", str(tmp_path / "pred"), "--no-pictures"]) == 0  # fmt: skip
    _, labels = _labels(tmp_path / "pred")
    assert labels.shape == (34688,)


def test_augmentation_is_refused_for_a_rig() -> None:
    from fuseseg.engine.data import build_dataset

    cfg = load_config(overrides=["data.source=nuscenes_info", f"data.train_split={INFO}", "data.sensor=nuscenes"])
    with pytest.raises(ValueError, match="data.augment=false"):
        build_dataset(cfg.data, "train", train=True)


def test_fuseseg_with_six_cameras_merges_the_per_camera_warps() -> None:
    """One fit for the six (sample, camera) pairs; the merged features equal six single-camera warps averaged over
    the cameras that see each pixel, and are zero where none does."""
    from fuseseg.data import collate
    from fuseseg.data.nuscenes import NuScenesInfoDataset
    from fuseseg.models import FuseSeg
    from fuseseg.models.fusion import fit_rig_warp
    from fuseseg_geo import SplineWarp, visibility_mask

    batch = collate([NuScenesInfoDataset(INFO, range_width=512, image_scale=0.2)[0]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = FuseSeg(crf=False).eval()
    field = fit_rig_warp(model.warp, batch)
    image_size = tuple(batch["image"].shape[-2:])
    sizes = {"target_size": (32, 128), "target_frame_size": (32, 512), "source_frame_size": image_size}
    features = torch.rand(6, 8, 6, 10, generator=torch.Generator().manual_seed(0))  # (B * K, C, h, w)
    merged = model.warp_features(features, field, **sizes)
    single, seen = [], []
    for k in range(6):
        corr = (batch["corr_range_xy"][:, k], batch["corr_image_xy"][:, k], batch["corr_mask"][:, k])
        single.append(SplineWarp(48)(features[k : k + 1], SplineWarp(48).fit(*corr), **sizes)[0])
        seen.append(visibility_mask(corr[0], (32, 128), (32, 512), corr[2])[0])
    weight = torch.stack(seen).float()[:, None]
    expected = (torch.stack(single) * weight).sum(0) / weight.sum(0).clamp_min(1)
    torch.testing.assert_close(merged[0], expected, rtol=1e-5, atol=1e-6)
    nobody = ~torch.stack(seen).any(0)
    assert bool(nobody.any()) and bool((merged[0][:, nobody] == 0).all())
    with torch.no_grad():
        logits = model(batch)
    assert tuple(logits.shape) == (1, 4, 32, 512) and bool(torch.isfinite(logits).all())


def test_a_rig_batch_does_not_export_but_its_weights_do() -> None:
    from fuseseg.data import collate
    from fuseseg.data.nuscenes import NuScenesInfoDataset
    from fuseseg.data.rig_sample import single_camera
    from fuseseg.models import FuseSeg

    sample = NuScenesInfoDataset(INFO, range_width=512, image_scale=0.2)[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = FuseSeg(crf=False).eval()
    with pytest.raises(ValueError, match="export graph takes one camera's image"):
        model.graph_inputs(collate([sample]))
    inputs = model.graph_inputs(collate([single_camera(sample, 0)]))  # the front camera alone: exportable
    assert tuple(inputs[2].shape) == (1, 3, 180, 320)


def test_a_sensor_table_in_the_configuration_equals_its_preset() -> None:
    """data.sensor as a table (what a user writes for a LiDAR without a preset) gives the preset's range image."""
    from fuseseg.engine.data import source_dataset

    spec = SensorSpec.nuscenes()
    table = {"name": "mine", "inclinations_deg": list(spec.inclinations_deg), "heights_m": list(spec.heights_m),
             "rings": list(spec.rings)}  # fmt: skip
    sets = ["data.source=nuscenes_info", f"data.train_split={INFO}", "data.range_width=512", "data.image_scale=0.1",
            "data.fov_deg=[-180, 180]"]  # fmt: skip
    preset = source_dataset(load_config(overrides=[*sets, "data.sensor=nuscenes"]).data, "train")[0]
    mine = source_dataset(load_config(overrides=sets, base={"data": {"sensor": table}}).data, "train")[0]
    assert torch.equal(mine["range_image"], preset["range_image"]) and torch.equal(mine["index"], preset["index"])
    assert tuple(mine["range_image"].shape) == (5, 32, 512)


def test_cameras_that_see_nothing_give_zero_features() -> None:
    """A front field of view: the back cameras see no range pixel; their pairs fit no warp, contribute nothing,
    and the model still segments the frame."""
    from fuseseg.data import collate
    from fuseseg.data.nuscenes import NuScenesInfoDataset
    from fuseseg.models import FuseSeg
    from fuseseg.models.fusion import fit_rig_warp

    sample = NuScenesInfoDataset(INFO, range_width=128, fov_deg=(-20.0, 20.0), image_scale=0.2)[0]
    counts = dict(zip(samples.NUSCENES_CAMERAS, sample["corr_mask"].sum(1).tolist()))
    assert counts["CAM_FRONT"] > 0 and counts["CAM_BACK"] == counts["CAM_BACK_LEFT"] == 0
    batch = collate([sample])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = FuseSeg(crf=False).eval()
    field = fit_rig_warp(model.warp, batch)
    back = samples.NUSCENES_CAMERAS.index("CAM_BACK")
    assert not bool(field.valid[0, back]) and bool(field.valid[0, samples.NUSCENES_CAMERAS.index("CAM_FRONT")])
    features = torch.zeros(6, 4, 6, 10)
    features[back] = 1.0  # only the blind camera has features: nothing may reach the range view
    sizes = {"target_size": (32, 32), "target_frame_size": (32, 128), "source_frame_size": (180, 320)}
    assert bool((model.warp_features(features, field, **sizes) == 0).all())
    with torch.no_grad():
        logits = model(batch)
    assert tuple(logits.shape) == (1, 4, 32, 128) and bool(torch.isfinite(logits).all())


def test_in_image_pixels_of_a_rig_are_those_any_camera_sees() -> None:
    """evaluate --only-in-image on a rig batch counts the pixels that at least one camera sees."""
    from fuseseg.data import collate
    from fuseseg.data.nuscenes import NuScenesInfoDataset
    from fuseseg.engine.metrics import in_image_mask

    sample = NuScenesInfoDataset(INFO, range_width=512, image_scale=0.2)[0]
    batch = collate([sample])
    seen = torch.zeros(32, 512, dtype=torch.bool)
    for k in range(6):
        cols, rows = sample["corr_range_xy"][k][sample["corr_mask"][k]].floor().long().unbind(-1)
        seen[rows, cols] = True
    assert torch.equal(in_image_mask(batch["corr_range_xy"], batch["corr_mask"], (32, 512))[0], seen)
    assert 0 < int(seen.sum()) < int(sample["mask"].sum())


@pytest.mark.slow
def test_infer_with_the_opencalib_json_pair(tmp_path: Path) -> None:
    """The calibration as OpenCalib's intrinsic / extrinsic JSON pair gives the labels of calib.txt."""
    folder = samples.opencalib_frame_dir("1")
    values = {}
    for line in (folder / "calib.txt").read_text().splitlines():
        key, _, rest = line.partition(":")
        values[key.strip()] = [float(v) for v in rest.split()]
    extrinsic = np.vstack([np.reshape(values["T"], (3, 4)), [0.0, 0.0, 0.0, 1.0]])
    intrinsic_json, extrinsic_json = tmp_path / "camera-intrinsic.json", tmp_path / "lidar-to-camera-extrinsic.json"
    intrinsic_json.write_text(json.dumps({"camera": {"param": {
        "cam_K": {"rows": 3, "cols": 3, "data": np.reshape(values["K"], (3, 3)).tolist()},
        "cam_dist": {"rows": 1, "cols": len(values["D"]), "data": [values["D"]]},
        "img_dist_w": 1920, "img_dist_h": 1200}}}))  # fmt: skip
    calib = {"lidar-to-camera": {"param": {"sensor_calib": {"data": extrinsic.tolist()}}}}
    extrinsic_json.write_text(json.dumps(calib))
    common = ["--velodyne", str(folder / "calib.pcd"), "--image", str(folder / "calib.jpg"), "--variant", "fuseseg",
              "--set", "data.sensor=fit", "--set", "data.image_scale=0.25", "--no-pictures"]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["infer", *common, "--calib", str(folder / "calib.txt"), "--out", str(tmp_path / "txt")]) == 0
        assert main(["infer", *common, "--calib", str(intrinsic_json), "--extrinsic", str(extrinsic_json),
                     "--out", str(tmp_path / "json")]) == 0  # fmt: skip
    txt, pair = np.load(tmp_path / "txt" / "1.label.npy"), np.load(tmp_path / "json" / "1.label.npy")
    assert txt.shape == (101340,) and np.array_equal(txt, pair)
