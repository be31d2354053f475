"""The configuration: the paper's defaults, the packaged files, overrides and the errors of bad input."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from fuseseg.config import (
    PRESETS,
    Config,
    ConfigError,
    config_from_dict,
    config_to_dict,
    dump_yaml,
    load_config,
    preset_path,
)


def test_defaults_are_the_papers() -> None:
    """paper: SGD lr 0.01 halved every 10k steps, momentum 0.9, wd 1e-4, clip 1, batch 32, weights, 48 points."""
    cfg = Config()
    assert (cfg.optim.name, cfg.optim.lr, cfg.optim.momentum, cfg.optim.weight_decay) == ("sgd", 0.01, 0.9, 1e-4)
    assert (cfg.optim.lr_step, cfg.optim.lr_gamma, cfg.optim.grad_clip) == (10000, 0.5, 1.0)
    assert cfg.train.batch_size == 32
    assert cfg.loss.class_weights == pytest.approx([1 / 15, 1, 10, 10]) and cfg.loss.coefficient == 15
    assert (cfg.model.variant, cfg.model.num_control_points, cfg.model.spline_order) == ("fuseseg", 48, 1)
    assert cfg.model.crf and cfg.model.crf_iterations == 3 and cfg.model.dropout == 0.5
    assert (cfg.model.warp_sampler, cfg.model.warp_occlusion, cfg.model.warp_mode) == ("fps", "keep", "spline")
    assert (cfg.data.range_width, cfg.data.fov_deg, cfg.data.image_scale) == (512, [-45.0, 45.0], 1.0)
    assert cfg.data.augment and cfg.data.flip_p == 0.5


def test_every_field_is_documented() -> None:
    def walk(obj: object) -> None:
        for f in dataclasses.fields(obj):  # type: ignore[arg-type]
            assert f.metadata.get("doc"), f"{type(obj).__name__}.{f.name} has no documentation"
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                walk(value)

    walk(Config())


def test_packaged_default_file_is_the_generated_one() -> None:
    """fuseseg/configs/default.yaml must stay equal to dump_yaml() (regenerate it when a field changes)."""
    assert preset_path("default").read_text() == dump_yaml()
    assert load_config("default") == Config()


@pytest.mark.parametrize("name", PRESETS)
def test_presets_load(name: str) -> None:
    load_config(name)


def test_dump_round_trips(tmp_path: Path) -> None:
    cfg = load_config(overrides=["model.variant=sqseg", "data.fov_deg=[-30, 30]", "optim.name=adamw"])
    path = tmp_path / "c.yaml"
    path.write_text(dump_yaml(cfg))
    assert load_config(path) == cfg
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_overrides_parse_values() -> None:
    cfg = load_config(overrides=["train.steps=10", "optim.lr=1e-3", "model.crf=false", "train.max_time_s=null"])
    assert cfg.train.steps == 10 and cfg.optim.lr == 1e-3 and cfg.model.crf is False and cfg.train.max_time_s is None
    assert isinstance(load_config(overrides=["optim.lr=1"]).optim.lr, float)  # an int is a fine float


def test_option_mappings_merge_key_by_key(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("data:\n  synthetic_options: {cars: [1, 2]}\n")
    cfg = load_config(path, ["data.synthetic_options.azimuth_steps=512"])
    assert cfg.data.synthetic_options == {"cars": [1, 2], "azimuth_steps": 512}


def test_toml_file(tmp_path: Path) -> None:
    pytest.importorskip("tomllib")
    path = tmp_path / "c.toml"
    path.write_text('[model]\nvariant = "sqseg_rgb"\n[train]\nsteps = 7\n')
    cfg = load_config(path)
    assert cfg.model.variant == "sqseg_rgb" and cfg.train.steps == 7


def test_unknown_key_names_it_and_suggests(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  stepz: 5\n")
    with pytest.raises(ConfigError, match=r"unknown key 'train.stepz' \(in .*c.yaml\)\. Did you mean 'steps'\?"):
        load_config(path)
    with pytest.raises(ConfigError, match="unknown key 'modle'"):
        load_config(overrides=["modle.variant=sqseg"])


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("train.steps=ten", r"train.steps: expected int, got 'ten'"),
        ("train.steps=1.5", r"train.steps: expected int, got 1.5"),
        ("model.crf=3", r"model.crf: expected bool"),
        ("data.fov_deg=45", r"data.fov_deg: expected a list"),
        (
            "model.variant=resnet",
            r"model.variant: Unknown model 'resnet': expected one of fuseseg, fuseseg_rrgb, sqseg, sqseg_rgb.* or an "
            r"import path 'package.module:Class'",
        ),
        ("model.num_control_points=2", r"model.num_control_points must be >= 3 .*, got 2"),
        ("optim.lr_gamma=-0.5", r"optim.lr_gamma must lie in \(0, 1\] .*, got -0.5"),
        ("optim.momentum=1.5", r"optim.momentum must lie in \[0, 1\), got 1.5"),
        ("loss.class_weights=[1, 1, -10, 10]", r"loss.class_weights must all be finite and > 0"),
        ("loss.class_weights=[1, 1, 10]", r"loss.class_weights needs 4 values \(unknown, car, pedestrian, cyclist\)"),
        ("loss.coefficient=0", r"loss.coefficient must be finite and > 0, got 0.0"),
        ("train.eval_every_epochs=-1", r"train.eval_every_epochs must be >= 1, or 0 \(only at the end\), got -1"),
        ("train.max_time_s=0", r"train.max_time_s must be > 0 or null"),
        ("train.threads=0", r"train.threads must be >= 1 or null, got 0"),
        ("data.flip_p=2", r"data.flip_p is a probability: it must lie in \[0, 1\], got 2.0"),
        ("data.fov_deg=[-200, 45]", r"data.fov_deg must be \[min, max\] with -180 <= min < max <= 180"),
        ("model.dropout=1", r"model.dropout is a drop probability: it must lie in \[0, 1\), got 1.0"),
        ("model.crf_iterations=0", r"model.crf_iterations must be >= 1"),
        ("model.fused_layers=[]", r"model.fused_layers must name at least one layer"),
        ("optim.weight_decay=-1", r"optim.weight_decay must be >= 0"),
        ("data.range_width=100", r"multiple of 16"),
        ("train", r"not of the form key=value"),
        ("model=3", r"model.*expected a mapping"),
        (
            "model.warp_sampler=random",
            r"model.warp_sampler \(in --set model.warp_sampler=random\): 'random' is not "
            r"one of fps, edge_aware",
        ),
        ("model.warp_occlusion=hide", r"model.warp_occlusion .*'hide' is not one of keep, drop"),
        ("model.warp_mode=exact", r"model.warp_mode .*'exact' is not one of spline, hybrid"),
        ("model.warp_mode=1", r"model.warp_mode: expected str, got 1"),
    ],
)
def test_wrong_values_are_clear_errors(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(overrides=[override])


def test_missing_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "absent.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: [1, 2\n")
    with pytest.raises(ConfigError, match="cannot parse"):
        load_config(bad)
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("3\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_config(scalar)


def test_warp_options_in_files_and_overrides(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("model:\n  warp_mode: hybrid\n  warp_sampler: edge_aware\n")
    cfg = load_config(path, ["model.warp_occlusion=drop", "model.warp_sampler=fps"])  # --set wins over the file
    assert (cfg.model.warp_sampler, cfg.model.warp_occlusion, cfg.model.warp_mode) == ("fps", "drop", "hybrid")
    path.write_text("model:\n  warp_mode: exact\n")
    with pytest.raises(ConfigError, match=r"model.warp_mode \(in .*c.yaml\): 'exact' is not one of spline, hybrid"):
        load_config(path)


def test_warp_choices_are_the_contracts() -> None:
    from fuseseg import config, contract

    fields = {f.name: f for f in dataclasses.fields(config.ModelConfig)}
    for key, choices in contract.WARP_OPTIONS.items():
        assert fields[key].metadata["choices"] is choices and fields[key].default == choices[0]  # the paper's first
    with pytest.raises(ValueError, match=r"warp_mode must be one of 'spline', 'hybrid'"):
        from fuseseg.models import FuseSeg

        FuseSeg(warp_mode="exact")


def test_variant_is_a_registered_name_or_an_import_path() -> None:
    from fuseseg.engine.modeling import build_from_config

    for name in ("fuseseg", "sqseg_rgb"):
        assert load_config(overrides=[f"model.variant={name}"]).model.variant == name
    cfg = load_config(overrides=["model.variant=fuseseg.models.squeezeseg:SqueezeSeg", "model.crf=false"])
    model = build_from_config(cfg.model)
    assert type(model).__name__ == "SqueezeSeg" and model.crf is None and not model.point_colors


def test_fused_layers_and_options_reach_the_model() -> None:
    from fuseseg.engine.modeling import build_from_config

    cfg = load_config(overrides=["model.fused_layers={fire2: 6, fire6: 13}", "model.crf=false"])
    model = build_from_config(cfg.model)
    assert model.fused_layers == {"fire2": 6, "fire6": 13}
    assert model.range_branch.fire7.in_channels == 384 + 96  # fire6's output widened by features[13]
    names = build_from_config(load_config(overrides=["model.fused_layers=[fire4]"]).model)
    assert names.fused_layers == {"fire4": 13}
    squeeze = build_from_config(load_config(overrides=["model.options={squeeze_before_warp: false}"]).model)
    assert squeeze.squeeze_before_warp is False
    with pytest.raises(ValueError, match=r"model.options sets \['order'\]: use the keys model.spline_order"):
        build_from_config(load_config(overrides=["model.options={order: 2}"]).model)
    with pytest.raises(TypeError, match=r"model 'sqseg' got unexpected arguments \['width'\]"):
        build_from_config(load_config(overrides=["model.variant=sqseg", "model.options={width: 3}"]).model)


def test_changed_keys() -> None:
    from fuseseg.config import changed_keys

    cfg = load_config(overrides=["optim.lr=0.02", "train.batch_size=4"])
    assert changed_keys({"optim": {"lr": 0.01}}, cfg) == {"optim.lr": (0.01, 0.02), "train.batch_size": (32, 4)}
    assert changed_keys(config_to_dict(cfg), cfg) == {}


@pytest.mark.parametrize("variant", ["fuseseg", "fuseseg_rrgb", "sqseg"])
def test_builder_passes_the_warp_options(variant: str) -> None:
    from fuseseg.engine.modeling import build_from_config

    sets = ["model.warp_sampler=edge_aware", "model.warp_occlusion=drop", "model.warp_mode=hybrid", "model.crf=false"]
    if variant == "sqseg":  # no warp: setting its options is an error, not a silently unused value
        with pytest.raises(ValueError, match=r"model.warp_sampler is set to 'edge_aware' but sqseg takes no"):
            build_from_config(load_config(overrides=[f"model.variant={variant}", *sets]).model)
        return
    model = build_from_config(load_config(overrides=[f"model.variant={variant}", *sets]).model)
    assert (model.warp.sampler, model.warp.occlusion, model.warp.mode) == ("edge_aware", "drop", "hybrid")
    default = build_from_config(load_config(overrides=[f"model.variant={variant}"]).model)
    assert (default.warp.sampler, default.warp.occlusion, default.warp.mode) == ("fps", "keep", "spline")
