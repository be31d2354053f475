"""Procedural street scenes: a road between two rows of buildings, with cars, people and street furniture.

Layout, in the LiDAR frame (x forward, y left, z up, the sensor 1.73 m above the ground as in KITTI): the ego
vehicle drives along +x in the right lane of a straight road of 7-14 m, with pavements of 2-5 m and facades on
both sides from 70 m behind to 90 m ahead. Facades on both sides matter beyond realism: every beam, the top one
included, then returns points to the left and to the right, which KITTI's scan order needs to delimit beams.

Cars drive or park in the lanes; pedestrians, cyclists and mannequins are drawn from *one* spatial distribution
(5-35 m away, mostly within the front 80 degrees, anywhere between the facades, any heading), so that where a
person-shaped object stands says nothing about its class. Parked bicycles (background) stand beside some of the
pedestrians and mannequins, or alone where people stand. Poles, trees, bushes and hedges line the pavements.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fuseseg.data.synthetic import objects
from fuseseg.data.synthetic.materials import Material
from fuseseg.data.synthetic.objects import BACKGROUND, Part
from fuseseg.data.synthetic.primitives import GroundPlane

__all__ = ["ObjectInfo", "Scene", "SceneConfig", "sample_scene"]


@dataclass(frozen=True)
class SceneConfig:
    """How many objects of each kind a scene holds (inclusive ``(min, max)`` ranges) and where people stand.

    Args:
        cars, pedestrians, cyclists, mannequins, parked_bicycles, poles, trees, bushes, hedges: count ranges.
        bicycle_beside_person: fraction of parked bicycles standing right beside a pedestrian or mannequin
            (otherwise they stand where people stand), so that "a person with bicycle points" is not "a cyclist"
            to the LiDAR.
        person_distance_m: range of distances from the sensor of pedestrians, cyclists and mannequins.
        person_azimuth_deg: half-width of the sector ahead where most people stand (the labelled front 90 deg).
        front_fraction: fraction of people and cars placed ahead; the rest anywhere around.
        sensor_height_m: height of the LiDAR origin above the ground (KITTI: 1.73 m).
    """

    cars: tuple[int, int] = (3, 8)
    pedestrians: tuple[int, int] = (1, 4)
    cyclists: tuple[int, int] = (1, 3)
    mannequins: tuple[int, int] = (1, 4)
    parked_bicycles: tuple[int, int] = (1, 3)
    bicycle_beside_person: float = 0.5
    poles: tuple[int, int] = (2, 6)
    trees: tuple[int, int] = (1, 5)
    bushes: tuple[int, int] = (1, 4)
    hedges: tuple[int, int] = (0, 3)
    person_distance_m: tuple[float, float] = (5.0, 35.0)
    person_azimuth_deg: float = 40.0
    front_fraction: float = 0.9
    sensor_height_m: float = 1.73


@dataclass(frozen=True)
class ObjectInfo:
    """One placed object: its kind (``car``, ``pedestrian``, ``cyclist``, ``mannequin``, ...), class id, instance
    id, ground position and heading, and the slice of :attr:`Scene.parts` it consists of."""

    kind: str
    label: int
    instance: int
    x: float
    y: float
    yaw: float
    parts: slice


@dataclass
class Scene:
    """A static scene: its parts (part 0 is the ground), the sun direction and the placed objects."""

    parts: list[Part]
    ground: float
    sun: np.ndarray
    objects: list[ObjectInfo]

    @property
    def part_labels(self) -> np.ndarray:
        """``(P,)`` int64 class id of every part."""
        return np.array([p.label for p in self.parts], dtype=np.int64)

    @property
    def part_instances(self) -> np.ndarray:
        """``(P,)`` int64 object id of every part (0 for stuff)."""
        return np.array([p.instance for p in self.parts], dtype=np.int64)

    def add(self, kind: str, x: float, y: float, yaw: float, new_parts: list[Part]) -> None:
        start = len(self.parts)
        self.parts.extend(new_parts)
        first = new_parts[0]
        self.objects.append(ObjectInfo(kind, first.label, first.instance, x, y, yaw, slice(start, len(self.parts))))


class _Footprints:
    """Discs already taken on the ground, so that objects do not interpenetrate."""

    def __init__(self) -> None:
        self.xyr: list[tuple[float, float, float]] = [(0.0, 0.0, 2.5)]  # the ego vehicle

    def free(self, x: float, y: float, r: float, beside: tuple[float, float] | None = None) -> bool:
        """Whether a disc fits; ``beside``: the centre of a disc it may overlap (the person a bicycle leans by)."""
        taken = np.asarray(self.xyr)
        ok = np.hypot(taken[:, 0] - x, taken[:, 1] - y) >= taken[:, 2] + r
        if beside is not None:
            ok |= (taken[:, 0] == beside[0]) & (taken[:, 1] == beside[1])
        return bool(ok.all())

    def take(self, x: float, y: float, r: float) -> None:
        self.xyr.append((x, y, r))


def _count(rng: np.random.Generator, bounds: tuple[int, int]) -> int:
    return int(rng.integers(bounds[0], bounds[1] + 1))


def _place(
    rng: np.random.Generator, footprints: _Footprints, radius: float, draw: Callable[[], tuple[float, float]]
) -> tuple[float, float] | None:
    """Draw positions until one is free (at most 20 tries; crowded scenes just get fewer objects)."""
    for _ in range(20):
        x, y = draw()
        if footprints.free(x, y, radius):
            footprints.take(x, y, radius)
            return x, y
    return None


def sample_scene(rng: np.random.Generator, config: SceneConfig | None = None) -> Scene:
    """Draw one street scene.

    Args:
        rng: the random generator (the scene is a pure function of its state).
        config: object counts and placement; defaults to :class:`SceneConfig`.

    Returns:
        the :class:`Scene`.
    """
    cfg = config or SceneConfig()
    ground = -cfg.sensor_height_m + rng.uniform(-0.03, 0.03)
    road_c, road_half = rng.uniform(0.5, 2.5), rng.uniform(3.5, 7.0)  # the ego drives right of the centre
    facade_l = road_c + road_half + rng.uniform(2.0, 5.0)
    facade_r = road_c - road_half - rng.uniform(2.0, 5.0)
    road = Material((0.22, 0.22, 0.23), rng.uniform(0.15, 0.4), texture="road", color2=(0.55, 0.53, 0.50),
                    phase=rng.uniform(0, 9), params=(road_c, road_half))  # fmt: skip
    elev, azim = np.radians(rng.uniform(25, 65)), rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    scene = Scene([Part(GroundPlane(ground), road, BACKGROUND, 0)], ground, sun, [])
    footprints = _Footprints()
    instance = 0

    for side, facade in ((1.0, facade_l), (-1.0, facade_r)):
        x = -70.0
        while x < 90.0:
            if rng.random() < 0.25:
                x += rng.uniform(2.0, 6.0)  # alleys and driveways
            length = rng.uniform(8.0, 30.0)
            fy = facade + side * rng.uniform(0.0, 1.5)
            scene.add("building", x, fy, 0.0, objects.building(rng, x, x + length, fy, side, ground))
            x += length

    # Lanes: (lateral position, heading) of the ego lane, the oncoming lane and the two parking strips.
    lanes = [(0.0, 0.0), (2.0 * road_c + 0.5, np.pi),
             (road_c - road_half + 1.1, 0.0), (road_c + road_half - 1.1, np.pi)]  # fmt: skip

    def draw_car() -> tuple[float, float]:
        lane_y, _ = lanes[rng.integers(len(lanes))]
        ahead = rng.random() < cfg.front_fraction
        return float(rng.uniform(5.0, 50.0) if ahead else rng.uniform(-40.0, 5.0)), lane_y + rng.uniform(-0.3, 0.3)

    for _ in range(_count(rng, cfg.cars)):
        spot = _place(rng, footprints, 2.4, draw_car)
        if spot is None:
            continue
        heading = min(lanes, key=lambda lane: abs(lane[0] - spot[1]))[1]
        yaw = heading + (np.pi if rng.random() < 0.3 and abs(spot[1]) > 2.0 else 0.0) + rng.normal(0.0, 0.05)
        instance += 1
        scene.add("car", *spot, yaw, objects.car(rng, *spot, yaw, ground, instance))

    def draw_person() -> tuple[float, float]:
        for _ in range(100):  # rejection to the street; nearly always done at once (the sector is mostly street)
            half = cfg.person_azimuth_deg if rng.random() < cfg.front_fraction else 180.0
            az, dist = np.radians(rng.uniform(-half, half)), rng.uniform(*cfg.person_distance_m)
            x, y = dist * np.cos(az), dist * np.sin(az)
            if facade_r + 0.8 < y < facade_l - 0.8:
                break
        return float(x), float(np.clip(y, facade_r + 0.8, facade_l - 0.8))

    kinds = (["pedestrian"] * _count(rng, cfg.pedestrians) + ["cyclist"] * _count(rng, cfg.cyclists)
             + ["mannequin"] * _count(rng, cfg.mannequins))  # fmt: skip
    builders = {"pedestrian": objects.pedestrian, "cyclist": objects.cyclist, "mannequin": objects.mannequin}
    for kind in rng.permutation(np.array(kinds, dtype=object)):
        spot = _place(rng, footprints, 0.9, draw_person)  # one radius for all: spacing must not tell classes
        if spot is None:
            continue
        yaw = rng.uniform(0.0, 2.0 * np.pi)
        instance += 1
        scene.add(str(kind), *spot, yaw, builders[str(kind)](rng, *spot, yaw, ground, instance))

    people = [o for o in scene.objects if o.kind in ("pedestrian", "mannequin")]
    for _ in range(_count(rng, cfg.parked_bicycles)):
        yaw = rng.uniform(0.0, 2.0 * np.pi)
        spot: tuple[float, float] | None = None
        if people and rng.random() < cfg.bicycle_beside_person:
            host = people[rng.integers(len(people))]
            side = 1.0 if rng.random() < 0.5 else -1.0
            offset = side * rng.uniform(0.55, 0.8)  # beside the person, parallel to its heading
            x, y = host.x - offset * np.sin(host.yaw), host.y + offset * np.cos(host.yaw)
            if footprints.free(x, y, 0.3, beside=(host.x, host.y)):
                footprints.take(x, y, 0.3)
                spot, yaw = (float(x), float(y)), host.yaw + rng.normal(0.0, 0.2)
        else:
            spot = _place(rng, footprints, 0.9, draw_person)
        if spot is not None:
            scene.add("parked_bicycle", *spot, yaw, objects.parked_bicycle(rng, *spot, yaw, ground))

    def draw_kerb() -> tuple[float, float]:
        side = 1.0 if rng.random() < 0.5 else -1.0
        return float(rng.uniform(-30.0, 60.0)), road_c + side * (road_half + rng.uniform(0.3, 1.0))

    def draw_wall() -> tuple[float, float]:
        inset = rng.uniform(0.6, 1.2)
        return float(rng.uniform(-30.0, 60.0)), facade_l - inset if rng.random() < 0.5 else facade_r + inset

    street = (
        ("pole", cfg.poles, 0.3, draw_kerb),
        ("tree", cfg.trees, 0.5, draw_kerb),
        ("bush", cfg.bushes, 1.0, draw_wall),
        ("hedge", cfg.hedges, 1.0, draw_wall),
    )
    for kind, bounds, radius, draw in street:
        for _ in range(_count(rng, bounds)):
            spot = _place(rng, footprints, radius, draw)
            if spot is not None:
                facing = 0.0 if spot[1] < road_c else np.pi  # signs face the road
                scene.add(kind, *spot, 0.0, _furniture(kind, rng, *spot, facing, ground))
    return scene


def _furniture(kind: str, rng: np.random.Generator, x: float, y: float, facing: float, ground: float) -> list[Part]:
    if kind == "pole":
        return objects.pole(rng, x, y, facing, ground)
    return {"tree": objects.tree, "bush": objects.bush, "hedge": objects.hedge}[kind](rng, x, y, ground)
