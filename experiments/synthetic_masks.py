"""Per-pixel class masks of synthetic camera images, for ``fuseseg rgb-lookup`` on the synthetic data.

The paper's RGB-only baseline labels points by a DeepLabv3+ segmentation of the image. No image segmenter is
trained here; instead the renderer's own ray cast gives the true class of every camera pixel (an *oracle*
segmentation: perfect classification, perfect boundaries). ``--factor F`` casts one ray per F x F block and
upsamples by nearest neighbour, which keeps the classification perfect but gives the blocky boundaries of a
network with output stride F. Either is an upper bound on a real RGB segmenter; what the lookup still gets wrong
comes from the geometry (the LiDAR-camera parallax: points hidden from the camera take the occluder's class,
points next to an object boundary take the neighbour's class).

Usage::

    python experiments/synthetic_masks.py --config miniature --out experiments/work/masks_oracle
    python experiments/synthetic_masks.py --config miniature --factor 8 --out experiments/work/masks_stride8
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from fuseseg.config import load_config
from fuseseg.data.synthetic.raycast import cast
from fuseseg.engine.data import source_dataset


def class_mask(dataset: object, index: int, factor: int = 1) -> np.ndarray:
    """``(H, W)`` uint8 true class of every pixel of scene ``index``'s camera image (0 for sky and stuff)."""
    frame = dataset.frame(index)  # type: ignore[attr-defined]
    camera, scene = frame.camera, frame.scene
    h, w = camera.size
    rays = camera.pixel_rays(1.0 / factor)  # one ray per factor x factor block, through its centre
    hs, ws = max(1, round(h / factor)), max(1, round(w / factor))
    _, part = cast(scene.parts, camera.center[None, :], rays, [None] * len(scene.parts))
    labels = np.where(part >= 0, scene.part_labels[np.clip(part, 0, None)], 0).astype(np.uint8)
    small = labels.reshape(hs, ws)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST) if factor > 1 else small


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="miniature", help="configuration whose synthetic split to mask")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="configuration override")
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument("--factor", type=int, default=1, help="mask resolution divisor (1: per pixel)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    cfg = load_config(args.config, args.overrides)
    if cfg.data.source != "synthetic":
        raise SystemExit("masks can only be generated for the synthetic source")
    dataset = source_dataset(cfg.data, args.split)
    args.out.mkdir(parents=True, exist_ok=True)
    for i in range(len(dataset)):  # type: ignore[arg-type]
        name = f"synthetic_{dataset.seed}_{i:06d}"  # type: ignore[attr-defined]  # SyntheticScenes' frame names
        cv2.imwrite(str(args.out / f"{name}.png"), class_mask(dataset, i, args.factor))
    print(f"{len(dataset)} masks written to {args.out}")  # type: ignore[arg-type]


if __name__ == "__main__":
    main()
