"""How much each sensor says about person-shaped objects: a model-free check of the data design.

For every pedestrian, cyclist and mannequin of a frame, :func:`person_features` describes its neighbourhood as
a LiDAR-only network could see it (the returns within 1 m of it: extent, point density, intensity, the share of
low points that a bicycle adds) and as the camera sees it (colour statistics of the pixels of its visible
returns). :func:`knn_accuracy` then classifies the objects by leave-one-out k-nearest neighbours on either set.
The design goal (:mod:`fuseseg.data.synthetic`) is that the LiDAR features leave pedestrians and mannequins at
chance while colour separates all three.
"""

from __future__ import annotations

import numpy as np

from fuseseg.data.synthetic.dataset import SyntheticFrame

__all__ = ["PERSON_KINDS", "knn_accuracy", "person_features"]

PERSON_KINDS = ("pedestrian", "cyclist", "mannequin")


def person_features(
    frame: SyntheticFrame, min_points: int = 20, fov_deg: float = 45.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per person-shaped object of the front field of view: LiDAR features, colour features, kind.

    Args:
        frame: a generated frame (:meth:`SyntheticScenes.frame`).
        min_points: objects with fewer returns within 1 m (or fewer than 5 visible ones) are skipped.
        fov_deg: half-width of the azimuth sector considered (the range image's 45 deg).

    Returns:
        ``lidar`` ``(K, 9)``, ``colour`` ``(K, 8)`` float64 and ``kind`` ``(K,)`` int64, an index into
        :data:`PERSON_KINDS`.
    """
    points, visible = frame.sweep.points, frame.visible
    xyz = points[:, :3].astype(np.float64)
    front = np.abs(np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))) < fov_deg
    uv, _ = frame.camera.project(xyz)
    h, w = frame.camera.size
    lidar, colour, kinds = [], [], []
    for obj in frame.scene.objects:
        if obj.kind not in PERSON_KINDS:
            continue
        near = front & (np.hypot(xyz[:, 0] - obj.x, xyz[:, 1] - obj.y) < 1.0) & (xyz[:, 2] > frame.scene.ground + 0.08)
        seen = near & visible
        if near.sum() < min_points or seen.sum() < 5:
            continue
        p = points[near].astype(np.float64)
        dist = float(np.hypot(*p[:, :2].mean(0)))
        spread = p[:, :2] - p[:, :2].mean(0)
        lidar.append([near.sum() * dist**2 / 1000.0, np.ptp(p[:, 2]), np.ptp(p[:, 0]), np.ptp(p[:, 1]),
                      p[:, 3].mean(), p[:, 3].std(), (p[:, 2] - p[:, 2].min() < 0.8).mean(), dist,
                      spread.std(0).max()])  # fmt: skip
        cols = np.clip(np.round(uv[seen, 0]).astype(int), 0, w - 1)
        rows = np.clip(np.round(uv[seen, 1]).astype(int), 0, h - 1)
        rgb = frame.image[rows, cols].astype(np.float64)
        chroma = rgb.max(1) - rgb.min(1)
        colour.append([*rgb.mean(0), *rgb.std(0), *np.percentile(chroma, [50, 90])])
        kinds.append(PERSON_KINDS.index(obj.kind))
    return np.asarray(lidar).reshape(-1, 9), np.asarray(colour).reshape(-1, 8), np.asarray(kinds, dtype=np.int64)


def knn_accuracy(features: np.ndarray, kinds: np.ndarray, k: int = 5) -> tuple[float, np.ndarray]:
    """Leave-one-out k-nearest-neighbour accuracy on standardised features.

    Args:
        features: ``(K, F)``.
        kinds: ``(K,)`` int64 classes in ``[0, C)``.
        k: neighbours.

    Returns:
        the accuracy and the ``(C, C)`` confusion matrix (rows: truth, columns: prediction).
    """
    num_classes = int(kinds.max()) + 1
    x = (features - features.mean(0)) / (features.std(0) + 1e-9)
    dist = ((x[:, None] - x[None]) ** 2).sum(-1)
    np.fill_diagonal(dist, np.inf)
    votes = kinds[np.argsort(dist, axis=1)[:, :k]]
    pred = np.array([np.bincount(v, minlength=num_classes).argmax() for v in votes])
    confusion = np.zeros((num_classes, num_classes), dtype=np.int64)
    np.add.at(confusion, (kinds, pred), 1)
    return float((pred == kinds).mean()), confusion
