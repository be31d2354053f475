"""The command line's surface: every subcommand has --help with its defaults; the entry points work."""

from __future__ import annotations

import subprocess
import sys

import pytest

from fuseseg.cli import build_parser, main

SUBCOMMANDS = ("train", "evaluate", "infer", "export", "bench", "rgb-lookup", "demo")


def _help(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def test_top_level_help_lists_every_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    out = _help(["--help"], capsys)
    for name in SUBCOMMANDS:
        assert name in out


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_every_subcommand_help_shows_defaults(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    out = _help([name, "--help"], capsys)
    assert f"usage: fuseseg {name}" in out and "(default:" in out


def test_train_help_lists_the_configuration_with_paper_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    out = _help(["train", "--help"], capsys)
    for line in ("optim.lr = 0.01", "optim.momentum = 0.9", "optim.weight_decay = 0.0001", "optim.lr_step = 10000",
                 "optim.grad_clip = 1.0", "train.batch_size = 32", "model.num_control_points = 48",
                 "model.warp_sampler = fps", "model.warp_occlusion = keep", "model.warp_mode = spline"):  # fmt: skip
        assert line in out


def test_infer_help_names_the_contract(capsys: pytest.CaptureFixture[str]) -> None:
    out = _help(["infer", "--help"], capsys)
    for option in ("--velodyne", "--image", "--calib", "--out", "--checkpoint", "--variant", ".label.npy"):
        assert option in out


def test_bench_defaults_to_the_papers_variants_and_takes_import_paths(capsys: pytest.CaptureFixture[str]) -> None:
    from fuseseg.contract import PAPER_VARIANTS

    out = " ".join(_help(["bench", "--help"], capsys).split())  # argparse wraps the help text
    assert f"(default: {','.join(PAPER_VARIANTS)})" in out and "registered models or import paths" in out
    args = build_parser().parse_args(["export", "--variant", "my_package.models:MyFusion", "--out", "m.onnx"])
    assert (args.variant, args.format, args.opset) == ("my_package.models:MyFusion", "onnx", 18)


def test_print_config_is_loadable_yaml(capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    assert main(["train", "--print-config", "--set", "model.variant=sqseg"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["model"]["variant"] == "sqseg"


def test_a_subcommand_is_required() -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args([])


def test_python_dash_m_entry_point() -> None:
    proc = subprocess.run([sys.executable, "-m", "fuseseg", "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.startswith("fuseseg ")


def test_warp_options_on_the_command_line(capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    values = ("model.warp_mode=hybrid", "model.warp_occlusion=drop", "model.warp_sampler=edge_aware")
    sets = [a for v in values for a in ("--set", v)]
    assert main(["train", "--print-config", *sets]) == 0
    printed = capsys.readouterr().out
    model = yaml.safe_load(printed)["model"]
    assert (model["warp_sampler"], model["warp_occlusion"], model["warp_mode"]) == ("edge_aware", "drop", "hybrid")
    assert "One of: spline, hybrid." in printed  # the key's documentation names its values
    assert main(["train", "--set", "model.warp_mode=exact"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "fuseseg train: error: model.warp_mode (in --set model.warp_mode=exact): 'exact' is not one of spline, hybrid"
    )
