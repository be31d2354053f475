"""Street objects as compositions of boxes, vertical cylinders and ellipsoids, with realistic sizes.

Every builder returns the :class:`Part` list of one object, standing on the ground at ``(x, y)`` and facing
``yaw`` (radians from the LiDAR's x axis). All sizes are in metres.

Pedestrians, mannequins and cyclist riders share one body builder (:func:`person_shapes`) and one reflectance
distribution: their geometry and LiDAR intensity come from the same random distribution, so only their colours
(and the bicycle, which the LiDAR mostly misses, and which also stands riderless next to pedestrians and
mannequins as background) tell them apart. See the design note of :mod:`fuseseg.data.synthetic`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fuseseg.data.synthetic.materials import RGB, Material
from fuseseg.data.synthetic.primitives import Box, Cylinder, Ellipsoid, Shape

__all__ = [
    "BACKGROUND",
    "CAR",
    "CYCLIST",
    "PEDESTRIAN",
    "Part",
    "building",
    "bush",
    "car",
    "cyclist",
    "hedge",
    "mannequin",
    "parked_bicycle",
    "pedestrian",
    "person_shapes",
    "pole",
    "tree",
]

# Class ids of fuseseg.data.sample.CLASS_NAMES.
BACKGROUND, CAR, PEDESTRIAN, CYCLIST = 0, 1, 2, 3


@dataclass(frozen=True)
class Part:
    """One primitive of the scene with its material, class id and object (instance) id (0 for stuff)."""

    shape: Shape
    material: Material
    label: int
    instance: int


# Palettes (RGB in [0, 1]). Pedestrians wear muted everyday colours with skin-coloured heads; mannequins are one
# pale plastic colour from head to toe; cyclists wear high-visibility jackets and bright helmets and ride a
# brightly painted bicycle. Any person-shaped object is one of the three, with the same size and reflectance.
_CLOTHES = ((0.10, 0.14, 0.32), (0.42, 0.10, 0.10), (0.32, 0.21, 0.12), (0.08, 0.08, 0.09), (0.10, 0.28, 0.15),
            (0.33, 0.33, 0.36), (0.20, 0.29, 0.48), (0.45, 0.36, 0.26))  # fmt: skip
_TROUSERS = ((0.07, 0.07, 0.08), (0.16, 0.20, 0.34), (0.22, 0.20, 0.18), (0.12, 0.12, 0.16))
_SKIN = ((0.86, 0.66, 0.52), (0.66, 0.46, 0.33), (0.40, 0.26, 0.18))
_MANNEQUIN = ((0.93, 0.93, 0.90), (0.80, 0.82, 0.85), (0.90, 0.84, 0.74))
_HIVIS = ((0.85, 0.92, 0.10), (0.98, 0.50, 0.05), (0.55, 0.95, 0.15))
_HELMET = ((0.90, 0.10, 0.10), (0.95, 0.95, 0.95), (0.10, 0.30, 0.90))
_BIKE = ((0.85, 0.10, 0.15), (0.10, 0.40, 0.90), (0.95, 0.75, 0.10), (0.10, 0.70, 0.30))
_PAINT = ((0.92, 0.92, 0.92), (0.06, 0.06, 0.07), (0.62, 0.63, 0.65), (0.60, 0.06, 0.06), (0.10, 0.18, 0.45),
          (0.35, 0.35, 0.37), (0.12, 0.28, 0.18), (0.70, 0.55, 0.30))  # fmt: skip
_FACADE = ((0.80, 0.74, 0.62), (0.62, 0.62, 0.60), (0.55, 0.28, 0.20), (0.90, 0.88, 0.84), (0.85, 0.78, 0.50))


def _pick(rng: np.random.Generator, palette: tuple[RGB, ...], jitter: float = 0.04) -> RGB:
    base = np.asarray(palette[rng.integers(len(palette))])
    return tuple(np.clip(base + rng.uniform(-jitter, jitter, 3), 0.0, 1.0).tolist())  # type: ignore[return-value]


def _axes(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit forward and left vectors (x, y) of an object facing ``yaw``."""
    return np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])


def person_shapes(rng: np.random.Generator, x: float, y: float, yaw: float, ground: float) -> dict[str, list[Shape]]:
    """Geometry of a standing person (1.55-1.92 m tall): legs, arms, torso and head.

    Returns:
        shapes by body region: ``legs`` (2 cylinders), ``arms`` (2 cylinders), ``torso`` (1 ellipsoid),
        ``head`` (1 ellipsoid).
    """
    height = rng.uniform(1.55, 1.92)
    hip, shoulder = 0.47 * height, 0.81 * height
    torso_rx, torso_ry = rng.uniform(0.11, 0.15), rng.uniform(0.17, 0.22)
    head_r, leg_r = rng.uniform(0.095, 0.115), rng.uniform(0.06, 0.08)
    stride = rng.uniform(-0.15, 0.15)  # walking: one leg forward, the opposite arm forward
    fwd, left = _axes(yaw)
    base = np.array([x, y])
    legs, arms = [], []
    for side in (-1.0, 1.0):
        foot = base + side * 0.09 * left + side * stride * fwd
        legs.append(Cylinder(*foot, ground, ground + hip + 0.05, leg_r))
        hand = base + side * (torso_ry + 0.05) * left - side * 0.5 * stride * fwd
        arms.append(Cylinder(*hand, ground + 0.45 * height, ground + shoulder, 0.045))
    torso_z = ground + 0.5 * (hip + shoulder)
    torso = Ellipsoid(np.array([x, y, torso_z]), np.array([torso_rx, torso_ry, 0.5 * (shoulder - hip) + 0.05]), yaw)
    head = Ellipsoid(
        np.array([x, y, ground + height - 1.15 * head_r]), np.array([head_r, 0.9 * head_r, 1.15 * head_r]), yaw
    )
    return {"legs": legs, "arms": arms, "torso": [torso], "head": [head]}


def _body_reflectance(rng: np.random.Generator) -> float:
    # One distribution for pedestrians, mannequins and riders alike: the LiDAR must not tell them apart.
    return float(rng.uniform(0.12, 0.5))


def _dress(shapes: dict[str, list[Shape]], colors: dict[str, Material], label: int, instance: int) -> list[Part]:
    return [Part(s, colors[region], label, instance) for region, group in shapes.items() for s in group]


def pedestrian(rng: np.random.Generator, x: float, y: float, yaw: float, ground: float, instance: int) -> list[Part]:
    """A pedestrian: muted clothes (sometimes striped), dark trousers, a skin-coloured head."""
    shapes = person_shapes(rng, x, y, yaw, ground)
    refl = _body_reflectance(rng)
    striped = rng.random() < 0.4
    top = Material(_pick(rng, _CLOTHES), refl, texture="stripes" if striped else "plain",
                   color2=_pick(rng, _CLOTHES), scale=rng.uniform(0.08, 0.2), phase=rng.uniform(0, 6.3))  # fmt: skip
    colors = {"legs": Material(_pick(rng, _TROUSERS), refl), "arms": top, "torso": top,
              "head": Material(_pick(rng, _SKIN), refl)}  # fmt: skip
    return _dress(shapes, colors, PEDESTRIAN, instance)


def mannequin(rng: np.random.Generator, x: float, y: float, yaw: float, ground: float, instance: int) -> list[Part]:
    """A shop mannequin (background): a pedestrian's shape and reflectance, one pale plastic colour."""
    shapes = person_shapes(rng, x, y, yaw, ground)
    refl = _body_reflectance(rng)  # drawn in the same order as for pedestrians: same shape and reflectance
    plastic = Material(_pick(rng, _MANNEQUIN, 0.03), refl)
    return _dress(shapes, dict.fromkeys(shapes, plastic), BACKGROUND, instance)


def cyclist(rng: np.random.Generator, x: float, y: float, yaw: float, ground: float, instance: int) -> list[Part]:
    """A cyclist: a pedestrian-like rider in a high-visibility jacket and helmet, on a bicycle.

    All parts carry the cyclist label, as KITTI's boxes include the bicycle.
    """
    shapes = person_shapes(rng, x, y, yaw, ground)
    refl = _body_reflectance(rng)
    jacket = Material(_pick(rng, _HIVIS), refl)
    colors = {"legs": Material(_pick(rng, _TROUSERS), refl), "arms": jacket, "torso": jacket,
              "head": Material(_pick(rng, _HELMET), refl)}  # fmt: skip
    return _dress(shapes, colors, CYCLIST, instance) + _bicycle(rng, x, y, yaw, ground, CYCLIST, instance)


def parked_bicycle(rng: np.random.Generator, x: float, y: float, yaw: float, ground: float) -> list[Part]:
    """A bicycle without a rider: background, as riderless bicycles are in KITTI (not "Cyclist")."""
    return _bicycle(rng, x, y, yaw, ground, BACKGROUND, 0)


def _bicycle(
    rng: np.random.Generator, x: float, y: float, yaw: float, ground: float, label: int, instance: int
) -> list[Part]:
    """A bicycle centred at ``(x, y)``: two spoked wheels (tyre rings), a top tube, a stem and a handlebar.

    Thin tubes and dark rubber: few LiDAR rays meet them and fewer return (dropout 0.8-0.9, reflectance 0.1),
    while the camera sees the brightly painted frame. A cyclist thus differs from a pedestrian mostly in the
    image.
    """
    fwd, _ = _axes(yaw)
    frame = Material(_pick(rng, _BIKE), 0.1, dropout=0.9)
    tyre = Material((0.05, 0.05, 0.05), 0.1, dropout=0.8)
    base = np.array([x, y])
    parts = []
    for side in (-1.0, 1.0):
        hub = base + side * 0.55 * fwd
        wheel = Ellipsoid(np.array([*hub, ground + 0.34]), np.array([0.34, 0.025, 0.34]), yaw, hole=0.82)
        parts.append(Part(wheel, tyre, label, instance))
    bar = base + 0.42 * fwd
    tubes = [Box(np.array([x, y, ground + 0.62]), np.array([0.45, 0.02, 0.025]), yaw),
             Box(np.array([*bar, ground + 1.0]), np.array([0.02, 0.24, 0.02]), yaw),
             Box(np.array([*bar, ground + 0.8]), np.array([0.02, 0.02, 0.2]), yaw)]  # fmt: skip
    return parts + [Part(s, frame, label, instance) for s in tubes]


def car(rng: np.random.Generator, x: float, y: float, yaw: float, ground: float, instance: int) -> list[Part]:
    """A passenger car (3.8-4.8 m long): body, glass cabin with a roof, four wheels."""
    length, width, height = rng.uniform(3.8, 4.8), rng.uniform(1.65, 1.9), rng.uniform(1.4, 1.6)
    clearance, body_h = 0.25, rng.uniform(0.62, 0.72)
    fwd, left = _axes(yaw)
    base = np.array([x, y])
    paint = Material(_pick(rng, _PAINT), rng.uniform(0.15, 0.45), texture="noise", amplitude=0.04,
                     scale=3.0, phase=rng.uniform(0, 6.3))  # fmt: skip
    glass = Material((0.10, 0.12, 0.15), 0.05, dropout=0.45)  # windows: dark, and glass scatters the laser away
    tyre = Material((0.04, 0.04, 0.04), 0.05, dropout=0.2)
    cabin_h = height - clearance - body_h - 0.04
    cabin_c = base - 0.05 * length * fwd
    parts = [
        Part(Box(np.array([x, y, ground + clearance + 0.5 * body_h]), np.array([length / 2, width / 2, body_h / 2]),
                 yaw), paint, CAR, instance),
        Part(Box(np.array([*cabin_c, ground + clearance + body_h + 0.5 * cabin_h]),
                 np.array([0.26 * length, 0.45 * width, 0.5 * cabin_h]), yaw), glass, CAR, instance),
        Part(Box(np.array([*cabin_c, ground + height - 0.02]), np.array([0.24 * length, 0.44 * width, 0.02]), yaw),
             paint, CAR, instance),
    ]  # fmt: skip
    for along in (-0.33, 0.33):
        for side in (-1.0, 1.0):
            hub = base + along * length * fwd + side * (width / 2 - 0.1) * left
            wheel = Ellipsoid(np.array([*hub, ground + 0.32]), np.array([0.32, 0.11, 0.32]), yaw)
            parts.append(Part(wheel, tyre, CAR, instance))
    return parts


def pole(rng: np.random.Generator, x: float, y: float, facing: float, ground: float) -> list[Part]:
    """A post or lamp pole (3-8 m), sometimes with a retro-reflective traffic sign facing ``facing``."""
    height, radius = rng.uniform(3.0, 8.0), rng.uniform(0.05, 0.14)
    metal = Material(_pick(rng, ((0.45, 0.46, 0.47), (0.25, 0.3, 0.25))), rng.uniform(0.2, 0.5))
    parts = [Part(Cylinder(x, y, ground, ground + height, radius), metal, BACKGROUND, 0)]
    if rng.random() < 0.4:
        fwd, _ = _axes(facing)
        center = np.array([*(np.array([x, y]) + (radius + 0.03) * fwd), ground + min(height, 3.2) - 0.4])
        sign = Material(_pick(rng, ((0.8, 0.1, 0.1), (0.1, 0.3, 0.8), (0.95, 0.95, 0.95), (0.95, 0.8, 0.1))), 0.8)
        parts.append(Part(Box(center, np.array([0.02, 0.32, 0.32]), facing), sign, BACKGROUND, 0))
    return parts


def tree(rng: np.random.Generator, x: float, y: float, ground: float) -> list[Part]:
    """A street tree: a trunk and an ellipsoidal crown of foliage (which lets some laser light through)."""
    trunk_h, trunk_r = rng.uniform(1.8, 3.0), rng.uniform(0.12, 0.25)
    crown = np.array([rng.uniform(1.2, 2.5), 0.0, rng.uniform(1.2, 2.2)])
    crown[1] = crown[0] * rng.uniform(0.8, 1.2)
    bark = Material(_pick(rng, ((0.30, 0.22, 0.15),)), 0.3, texture="noise", amplitude=0.15, scale=0.3)
    leaves = Material(_pick(rng, ((0.15, 0.38, 0.12), (0.25, 0.45, 0.15))), 0.45, dropout=0.15,
                      texture="foliage", scale=0.25, phase=rng.uniform(0, 6.3))  # fmt: skip
    center = np.array([x, y, ground + trunk_h + 0.8 * crown[2]])
    return [Part(Cylinder(x, y, ground, ground + trunk_h + 0.3, trunk_r), bark, BACKGROUND, 0),
            Part(Ellipsoid(center, crown, rng.uniform(0, np.pi)), leaves, BACKGROUND, 0)]  # fmt: skip


def bush(rng: np.random.Generator, x: float, y: float, ground: float) -> list[Part]:
    """A roadside bush (0.8-2 m high)."""
    radii = np.array([rng.uniform(0.5, 1.5), rng.uniform(0.5, 1.2), rng.uniform(0.5, 1.1)])
    leaves = Material(_pick(rng, ((0.18, 0.40, 0.14), (0.30, 0.42, 0.18))), 0.45, dropout=0.1,
                      texture="foliage", scale=0.2, phase=rng.uniform(0, 6.3))  # fmt: skip
    shape = Ellipsoid(np.array([x, y, ground + 0.75 * radii[2]]), radii, rng.uniform(0, np.pi))
    return [Part(shape, leaves, BACKGROUND, 0)]


def hedge(rng: np.random.Generator, x: float, y: float, ground: float) -> list[Part]:
    """A trimmed hedge along the street (2-8 m long, 0.8-1.6 m high)."""
    half = np.array([rng.uniform(1.0, 4.0), rng.uniform(0.3, 0.5), 0.0])
    half[2] = rng.uniform(0.4, 0.8)
    leaves = Material(_pick(rng, ((0.14, 0.34, 0.12),)), 0.45, dropout=0.1, texture="foliage", scale=0.15,
                      phase=rng.uniform(0, 6.3))  # fmt: skip
    return [Part(Box(np.array([x, y, ground + half[2]]), half, 0.0), leaves, BACKGROUND, 0)]


def building(rng: np.random.Generator, x0: float, x1: float, facade_y: float, side: float, ground: float) -> list[Part]:
    """A building whose facade faces the street at ``y = facade_y``, spanning ``x0..x1``, on side ``side`` (+-1)."""
    height, depth = rng.uniform(5.0, 22.0), rng.uniform(8.0, 15.0)
    center = np.array([0.5 * (x0 + x1), facade_y + side * 0.5 * depth, ground + 0.5 * height])
    wall = Material(_pick(rng, _FACADE), rng.uniform(0.1, 0.7), texture="facade",
                    color2=_pick(rng, ((0.15, 0.18, 0.22), (0.25, 0.3, 0.35))), scale=rng.uniform(1.8, 3.5),
                    phase=rng.uniform(0, 1), params=(ground,))  # fmt: skip
    return [Part(Box(center, np.array([0.5 * (x1 - x0), 0.5 * depth, 0.5 * height]), 0.0), wall, BACKGROUND, 0)]
