"""Procedural scenes for the simulated scanner.

A :class:`Scene` is a terrain heightfield (with a semantic class and an albedo per cell) plus a
table of primitives (yawed boxes, vertical cylinders, ellipsoids) standing on it. The presets
build scenes from a seed:

* :func:`urban` -- a straight road with lane markings, 10-20 cm curbs, sidewalks, a parking
  strip, parked and moving cars, pedestrians, cyclists, poles, building walls and trees whose
  canopies overhang the road.
* :func:`suburban` -- a narrower road, lawns (terrain), low fences, houses set back, hedges.
* :func:`hilly` -- rolling terrain with slopes up to 15 deg, a ramp and hill crests that hide
  the ground behind them; a few cars and trees.
* :func:`offroad` -- rough terrain (centimetre-scale roughness plus tall-grass texture),
  bushes, rocks and trees.

World frame: x forward, y left, z up, metres; the sensor stands above the origin. The
semantic ids follow SemanticKITTI where it has the class (see :data:`CLASSES`); ``curb`` (47)
is this simulator's own id and counts as ground (traversable, and SemanticKITTI folds curbs
into sidewalk; :func:`pcground.sim.to_semantickitti` maps it to 48).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Scene", "CLASSES", "GROUND_CLASSES", "PRESETS", "urban", "suburban", "hilly",
           "offroad", "flat", "make_scene"]

#: Semantic class name -> id (SemanticKITTI ids; curb 47 is the simulator's own).
CLASSES = {
    "road": 40, "parking": 44, "sidewalk": 48, "other-ground": 49, "lane-marking": 60,
    "terrain": 72, "curb": 47, "car": 10, "bicyclist": 31, "person": 30, "pole": 80,
    "building": 50, "fence": 51, "vegetation": 70, "trunk": 71, "other-object": 99,
}
#: Classes that are ground: surfaces traversable by pedestrians, cars and bikes.
GROUND_CLASSES = frozenset({40, 44, 47, 48, 49, 60, 72})

#: Typical albedo (return strength at normal incidence, 0..1) per class.
ALBEDO = {40: 0.22, 44: 0.25, 47: 0.35, 48: 0.32, 49: 0.3, 60: 0.75, 72: 0.4, 10: 0.45,
          31: 0.35, 30: 0.3, 80: 0.55, 50: 0.4, 51: 0.5, 70: 0.5, 71: 0.3, 99: 0.4}


@dataclass
class Scene:
    """Terrain heightfield plus primitives.

    Attributes
    ----------
    height : float32 (NY, NX)
        Terrain height, metres; cell (i, j) is at ``(x0 + j * res, y0 + i * res)``.
    classes : int32 (NY, NX)
        Semantic id of each terrain cell.
    albedo : float32 (NY, NX)
    x0, y0, res : float
        Grid origin and spacing, metres.
    prims : float64 (P, 10)
        Primitive table (kind, cx, cy, z0, a, b, c, yaw, class, albedo); see
        :mod:`pcground._kernels.raycast`.
    name, seed : str, int
    """

    height: np.ndarray
    classes: np.ndarray
    albedo: np.ndarray
    x0: float
    y0: float
    res: float
    prims: np.ndarray = field(default_factory=lambda: np.zeros((0, 10)))
    name: str = "custom"
    seed: int = 0

    def ground_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Nearest-cell terrain height at world points (x, y)."""
        ix = np.clip(np.round((np.asarray(x) - self.x0) / self.res).astype(int), 0,
                     self.height.shape[1] - 1)
        iy = np.clip(np.round((np.asarray(y) - self.y0) / self.res).astype(int), 0,
                     self.height.shape[0] - 1)
        return self.height[iy, ix]


class _Builder:
    def __init__(self, seed: int, extent: float = 90.0, res: float = 0.1):
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.res = res
        n = int(round(2 * extent / res)) + 1
        self.x0 = self.y0 = -extent
        ax = self.x0 + res * np.arange(n)
        self.X, self.Y = np.meshgrid(ax, ax)
        self.h = np.zeros((n, n), dtype=np.float64)
        self.relief = np.zeros((n, n), dtype=np.float64)  # smooth terrain shape, slope-capped
        self.max_slope_deg = 15.0
        self.flat_radius = 0.0
        self.cls = np.full((n, n), CLASSES["terrain"], dtype=np.int32)
        self.prims: list[list[float]] = []

    # --- terrain ---------------------------------------------------------------------------
    def paint(self, region: np.ndarray, name: str, raise_by: float | None = None) -> None:
        self.cls[region] = CLASSES[name]
        if raise_by is not None:
            self.h[region] += raise_by

    def street(self, half_road: float, curb: float, sidewalk: float, parking: float = 0.0,
               markings: bool = True, cross: bool = False) -> None:
        """A road along x (and optionally a cross street along y)."""
        ay = np.abs(self.Y)
        road = ay <= half_road
        if cross:
            road |= np.abs(self.X - 25.0) <= half_road
        self.paint(np.ones_like(road), "terrain")
        walk = (~road) & (ay <= half_road + sidewalk)
        if cross:
            walk |= (~road) & (np.abs(self.X - 25.0) <= half_road + sidewalk)
        self.paint(road, "road")
        if parking > 0:
            park = road & (ay >= half_road - parking)
            self.paint(park, "parking")
        if markings:
            dash = (np.abs(self.Y) < 0.08) & ((np.floor(self.X / 3.0) % 2) == 0) & road
            self.paint(dash, "lane-marking")
        self.paint(walk, "sidewalk", raise_by=curb)
        # curb faces: the one-cell band between road and sidewalk
        edge = walk & (ay <= half_road + self.res * 1.5)
        if cross:
            edge |= walk & (np.abs(np.abs(self.X - 25.0) - half_road) <= self.res * 1.5)
        self.cls[edge] = CLASSES["curb"]

    def slope(self, grade_x: float, grade_y: float = 0.0) -> None:
        self.relief += grade_x * self.X + grade_y * self.Y

    def hills(self, n: int, height: tuple[float, float], width: tuple[float, float],
              max_slope_deg: float = 15.0) -> None:
        for _ in range(n):
            cx, cy = self.rng.uniform(-70, 70, 2)
            if np.hypot(cx, cy) < 12:
                cx += 20
            w = self.rng.uniform(*width)
            hgt = self.rng.uniform(*height) * self.rng.choice([-0.4, 1.0, 1.0])
            # steepest slope of a Gaussian bump: hgt / (w * sqrt(e)); cap it
            cap = np.tan(np.radians(max_slope_deg)) * w * np.sqrt(np.e)
            hgt = float(np.clip(hgt, -cap, cap))
            self.relief += hgt * np.exp(-((self.X - cx) ** 2 + (self.Y - cy) ** 2) / (2 * w * w))

    def ramp(self, x_start: float, length: float, rise: float, half_width: float) -> None:
        t = np.clip((self.X - x_start) / length, 0, 1)
        # full rise on the carriageway, blended to zero over 4 m beside it (no cliffs)
        w = np.clip((half_width + 4.0 - np.abs(self.Y)) / 4.0, 0, 1)
        self.relief += rise * t * w

    def rough(self, amplitude: float, grass: float = 0.0) -> None:
        noise = self.rng.normal(0, 1, self.h.shape)
        # smooth at ~0.5 m by separable box filtering
        k = 5
        ker = np.ones(k) / k
        sm = np.apply_along_axis(lambda r: np.convolve(r, ker, mode="same"), 1, noise)
        sm = np.apply_along_axis(lambda r: np.convolve(r, ker, mode="same"), 0, sm)
        self.relief += amplitude * sm / (sm.std() + 1e-9)
        if grass > 0:
            self.grass(grass)

    def grass(self, amplitude: float) -> None:
        """Tall-grass texture: per-cell random height on terrain cells (stays ground)."""
        terrain = self.cls == CLASSES["terrain"]
        self.h[terrain] += amplitude * np.abs(self.rng.normal(0, 1, terrain.sum())).clip(0, 2.5)

    def flatten_near_origin(self, radius: float = 4.0) -> None:
        """Keep the relief flat within ``radius`` of the sensor (the vehicle stands there)."""
        self.flat_radius = radius

    def finish_terrain(self) -> None:
        """Blend the relief to flat near the origin, cap its slope, add it to the terrain.

        Objects placed afterwards stand on the final surface.
        """
        if not self.relief.any():
            return
        r = np.hypot(self.X, self.Y)
        t = np.clip((r - self.flat_radius) / 15.0, 0, 1) if self.flat_radius > 0 else 1.0
        rel = self.relief * (t * t * (3 - 2 * t))  # smoothstep blend
        gy, gx = np.gradient(rel, self.res)
        gmax = float(np.hypot(gx, gy).max())
        cap = np.tan(np.radians(self.max_slope_deg))
        if gmax > cap:
            rel *= cap / gmax
        self.h += rel
        self.relief[:] = 0.0

    # --- objects -----------------------------------------------------------------------------
    def z_at(self, x: float, y: float) -> float:
        j = int(np.clip(round((x - self.x0) / self.res), 0, self.h.shape[1] - 1))
        i = int(np.clip(round((y - self.y0) / self.res), 0, self.h.shape[0] - 1))
        return float(self.h[i, j])

    def box(self, x, y, length, width, height, yaw, name, z=None, albedo=None):
        z = self.z_at(x, y) if z is None else z
        cid = CLASSES[name]
        self.prims.append([0, x, y, z, length / 2, width / 2, height, yaw, cid,
                           ALBEDO[cid] if albedo is None else albedo])

    def cylinder(self, x, y, radius, height, name, z=None):
        z = self.z_at(x, y) if z is None else z
        cid = CLASSES[name]
        self.prims.append([1, x, y, z, radius, radius, height, 0, cid, ALBEDO[cid]])

    def ellipsoid(self, x, y, z, a, b, c, name):
        cid = CLASSES[name]
        self.prims.append([2, x, y, z, a, b, c, 0, cid, ALBEDO[cid]])

    def car(self, x, y, yaw):
        r = self.rng
        length, width = r.uniform(3.9, 4.9), r.uniform(1.7, 1.95)
        z = self.z_at(x, y)
        self.box(x, y, length, width, r.uniform(0.75, 0.95), yaw, "car", z=z + 0.25,
                 albedo=r.uniform(0.2, 0.8))
        cl = length * r.uniform(0.5, 0.6)
        self.box(x - 0.1 * length * np.cos(yaw), y - 0.1 * length * np.sin(yaw), cl,
                 width * 0.9, r.uniform(0.45, 0.6), yaw, "car", z=z + 1.05)
        for sx in (-0.32, 0.32):  # wheels as short cylinders at the sides
            for sy in (-0.45, 0.45):
                wx = x + sx * length * np.cos(yaw) - sy * width * np.sin(yaw)
                wy = y + sx * length * np.sin(yaw) + sy * width * np.cos(yaw)
                self.cylinder(wx, wy, 0.3, 0.55, "car", z=z)

    def person(self, x, y):
        r = self.rng
        hgt = r.uniform(1.55, 1.9)
        self.cylinder(x, y, r.uniform(0.17, 0.24), hgt * 0.85, "person")
        self.ellipsoid(x, y, self.z_at(x, y) + hgt * 0.92, 0.11, 0.11, 0.13, "person")

    def cyclist(self, x, y, yaw):
        self.box(x, y, 1.7, 0.12, 1.0, yaw, "bicyclist")
        self.cylinder(x, y, 0.2, 1.7, "bicyclist", z=self.z_at(x, y) + 0.3)

    def tree(self, x, y, overhang_to_y: float | None = None):
        r = self.rng
        trunk = r.uniform(2.2, 3.5)
        self.cylinder(x, y, r.uniform(0.12, 0.25), trunk + 0.5, "trunk")
        rad = r.uniform(1.8, 3.2)
        cy = y if overhang_to_y is None else y + np.sign(overhang_to_y - y) * rad * 0.5
        self.ellipsoid(x, cy, self.z_at(x, y) + trunk + rad * 0.6, rad, rad, rad * 0.7,
                       "vegetation")

    def bush(self, x, y):
        r = self.rng
        a = r.uniform(0.4, 1.3)
        self.ellipsoid(x, y, self.z_at(x, y) + a * 0.5, a, a * r.uniform(0.7, 1.3), a * 0.7,
                       "vegetation")

    def build(self, name: str) -> Scene:
        prims = np.asarray(self.prims, dtype=np.float64).reshape(-1, 10)
        lut = np.full(int(self.cls.max()) + 1, 0.4, dtype=np.float32)
        for cid, a in ALBEDO.items():
            if cid < lut.size:
                lut[cid] = a
        alb = lut[self.cls]
        alb *= self.rng.uniform(0.85, 1.15, alb.shape).astype(np.float32)
        return Scene(self.h.astype(np.float32), self.cls, np.clip(alb, 0, 1), self.x0, self.y0,
                     self.res, prims, name, self.seed)


def _free(b: _Builder, x: float, y: float, clear: float = 2.5) -> bool:
    return np.hypot(x, y) > clear


def urban(seed: int = 0) -> Scene:
    """City street: road, curbs, sidewalks, parking, cars, people, cyclists, poles, walls, trees."""
    b = _Builder(seed)
    r = b.rng
    half = r.uniform(3.5, 6.0)
    curb = r.uniform(0.10, 0.20)
    walk = r.uniform(2.5, 4.5)
    b.street(half, curb, walk, parking=2.2, cross=r.random() < 0.6)
    b.slope(r.uniform(-0.02, 0.02), r.uniform(-0.01, 0.01))
    b.finish_terrain()
    for side in (-1, 1):  # building walls with gaps
        x = -85.0
        y_wall = side * (half + walk + r.uniform(0.5, 3.0))
        while x < 85:
            length = r.uniform(8, 30)
            if r.random() < 0.85 and not (abs(x + length / 2 - 25) < 8):
                b.box(x + length / 2, y_wall + side * 4, length, 8, r.uniform(6, 20), 0.0,
                      "building")
            x += length + r.uniform(0, 6)
    for side in (-1, 1):  # parked cars
        x = -60.0
        while x < 60:
            if r.random() < 0.6 and abs(x) > 3:
                b.car(x, side * (half - 1.1), r.normal(0, 0.04))
            x += r.uniform(5.5, 9)
    for _ in range(r.integers(2, 6)):  # moving cars in the lanes
        x = r.uniform(-50, 50)
        if abs(x) > 6:
            b.car(x, r.choice([-1, 1]) * half * 0.35, r.normal(0, 0.05) + r.choice([0, np.pi]))
    for _ in range(r.integers(4, 12)):  # pedestrians on the sidewalks
        x, side = r.uniform(-40, 40), r.choice([-1, 1])
        b.person(x, side * (half + r.uniform(0.5, walk - 0.3)))
    for _ in range(r.integers(0, 3)):
        x = r.uniform(-30, 30)
        if abs(x) > 4:
            b.cyclist(x, r.uniform(-half * 0.6, half * 0.6), r.choice([0, np.pi]))
    for side in (-1, 1):  # poles and trees along the curb
        for x in np.arange(-70, 70, r.uniform(12, 20)):
            b.cylinder(x + r.normal(0, 0.5), side * (half + 0.6), r.uniform(0.06, 0.12),
                       r.uniform(4, 8), "pole")
        for x in np.arange(-65, 65, r.uniform(10, 18)):
            if r.random() < 0.7:
                b.tree(x + r.normal(0, 1), side * (half + walk * 0.6), overhang_to_y=0.0)
    return b.build("urban")


def suburban(seed: int = 0) -> Scene:
    """Residential street: lawns, fences, houses set back, hedges, a few cars."""
    b = _Builder(seed)
    r = b.rng
    half = r.uniform(3.0, 4.0)
    b.street(half, r.uniform(0.1, 0.15), r.uniform(1.5, 2.2), markings=False)
    b.hills(4, (0.3, 1.2), (10, 25), max_slope_deg=6)
    b.flatten_near_origin(half + 3)
    b.max_slope_deg = 6.0
    b.finish_terrain()
    for side in (-1, 1):
        for x in np.arange(-80, 80, r.uniform(18, 26)):
            sb = half + r.uniform(8, 14)
            b.box(x + r.normal(0, 2), side * (sb + 5), r.uniform(9, 14), 9, r.uniform(5, 8),
                  r.normal(0, 0.05), "building")
            if r.random() < 0.6:
                b.box(x, side * (sb - 2), r.uniform(8, 14), 0.1, r.uniform(0.8, 1.4), 0.0,
                      "fence")
            if r.random() < 0.5:
                b.box(x + 6, side * (half + 2.7), r.uniform(3, 8), 0.8, r.uniform(0.8, 1.6),
                      0.0, "vegetation")
        for x in np.arange(-60, 60, r.uniform(15, 30)):
            if r.random() < 0.5:
                b.car(x, side * (half - 1.0), r.normal(0, 0.05))
            if r.random() < 0.6:
                b.tree(x + 5, side * (half + r.uniform(4, 7)))
    for _ in range(r.integers(1, 5)):
        x, side = r.uniform(-30, 30), r.choice([-1, 1])
        if abs(x) > 3:
            b.person(x, side * (half + 1.0))
    return b.build("suburban")


def hilly(seed: int = 0) -> Scene:
    """Rolling terrain (slopes <= 15 deg), a ramp, crests hiding the ground behind them."""
    b = _Builder(seed)
    r = b.rng
    half = r.uniform(3.0, 4.5)
    b.street(half, 0.0, 0.0, markings=True)
    b.hills(14, (2.0, 8.0), (8, 20), max_slope_deg=15)
    b.slope(r.uniform(-0.08, 0.08), r.uniform(-0.03, 0.03))
    b.ramp(r.uniform(10, 25), r.uniform(8, 15), r.uniform(1.0, 2.5), half)
    b.flatten_near_origin(5.0)
    b.max_slope_deg = 15.0
    b.finish_terrain()
    for _ in range(r.integers(2, 6)):
        x = r.uniform(-50, 50)
        if abs(x) > 6:
            b.car(x, r.choice([-1, 1]) * half * 0.4, r.normal(0, 0.05))
    for _ in range(r.integers(8, 20)):
        x, y = r.uniform(-70, 70, 2)
        if abs(y) > half + 2:
            b.tree(x, y)
    for _ in range(r.integers(5, 15)):
        x, y = r.uniform(-50, 50, 2)
        if abs(y) > half + 1:
            b.bush(x, y)
    return b.build("hilly")


def offroad(seed: int = 0) -> Scene:
    """Rough terrain, tall-grass texture, bushes, rocks and trees; no paved road."""
    b = _Builder(seed)
    r = b.rng
    b.hills(10, (0.5, 4.0), (6, 18), max_slope_deg=12)
    b.rough(0.04, grass=0.0)
    b.flatten_near_origin(3.0)
    b.max_slope_deg = 12.0
    b.finish_terrain()
    track = np.abs(b.Y - 0.05 * b.X) <= 1.8
    b.paint(track, "other-ground")
    b.grass(0.04)
    for _ in range(r.integers(20, 45)):
        x, y = r.uniform(-60, 60, 2)
        if _free(b, x, y, 3.5) and abs(y - 0.05 * x) > 2.2:
            b.bush(x, y)
    for _ in range(r.integers(5, 15)):
        x, y = r.uniform(-60, 60, 2)
        if _free(b, x, y, 4) and abs(y - 0.05 * x) > 2.5:
            a = r.uniform(0.3, 0.9)
            b.ellipsoid(x, y, b.z_at(x, y) + a * 0.3, a, a * 0.8, a * 0.6, "other-object")
    for _ in range(r.integers(8, 20)):
        x, y = r.uniform(-70, 70, 2)
        if _free(b, x, y, 5) and abs(y - 0.05 * x) > 3:
            b.tree(x, y)
    return b.build("offroad")


def flat(seed: int = 0, *, objects: bool = False) -> Scene:
    """An infinite-looking flat terrain plane at z = 0 (all ground), for tests."""
    b = _Builder(seed)
    b.paint(np.ones_like(b.cls, dtype=bool), "road")
    if objects:
        b.box(12.0, 0.0, 0.4, 6.0, 3.0, 0.0, "building")
    return b.build("flat")


PRESETS = {"urban": urban, "suburban": suburban, "hilly": hilly, "offroad": offroad,
           "flat": flat}


def make_scene(name: str, seed: int = 0) -> Scene:
    """Build a preset scene by name (``urban``, ``suburban``, ``hilly``, ``offroad``, ``flat``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown scene preset {name!r}; valid: {', '.join(PRESETS)}")
    return PRESETS[name](seed)
