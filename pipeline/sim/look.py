"""What the simulated cameras' pixels look like, so that a segmenter must use shape and context
rather than colour: every object draws a material from its class's palette of the town's
shared paints and surfaces (red cars, buses and brick; grey concrete walls, roads and silver
cars; greens of trees, grass, fences and clothes), with a brightness and tint jitter; faces are
shaded by their normal and the drive's sun (ambient + Lambert) and fade with distance into the
drive's haze; the ground's sidewalk and terrain squares take a material per block and fade per
image row; the sky is a vertical gradient (clear, hazy or overcast per drive); the sensor adds
noise (a per-camera fixed-pattern tile at a per-frame offset: see NOISE_TILE).

All of it is deterministic: materials are hashes of (object id, seed), the sun, sky and road
are drawn from the seed, the noise from (seed, camera, timestamp), so the same seed gives the
same bytes, and the labels do not depend on any of it."""

from __future__ import annotations

import weakref
from functools import lru_cache
from typing import TYPE_CHECKING, Callable

import numpy as np

from pipeline.classes import TRAIN_ID
from pipeline.seeding import rng_for
from pipeline.sim.frame import Noise

if TYPE_CHECKING:
    from pipeline.sim.world import World

# The town's paints and surfaces (sRGB 0-255). Classes draw from shared ones, so that in one
# frame a grey car, a concrete wall and the road, or a white van, a rendered house and an
# overcast sky, can have the same colour: only shape and context tell them apart.
MATERIALS: dict[str, tuple[int, int, int]] = {
    "asphalt": (82, 82, 86), "dark asphalt": (66, 66, 70), "worn asphalt": (104, 102, 100), "concrete": (142, 142, 138),
    "pale concrete": (178, 175, 168), "white": (226, 226, 222), "cream": (206, 192, 152),
    "brick": (152, 82, 62), "dark brick": (110, 62, 50), "sandstone": (188, 160, 112), "black": (28, 28, 32),
    "dark grey": (60, 60, 64), "silver": (170, 172, 178), "red": (176, 36, 32), "blue": (40, 62, 150),
    "navy": (32, 40, 86), "green": (46, 96, 56), "dark green": (34, 70, 40), "leaf": (70, 120, 46),
    "olive": (120, 138, 56), "grass": (102, 140, 66), "dry grass": (142, 146, 88), "brown": (110, 80, 56),
    "yellow": (212, 186, 42), "orange": (210, 120, 36), "glass": (92, 108, 128),
}
# per class: the materials an object draws from (a name twice is twice as likely)
PALETTES: dict[str, tuple[str, ...]] = {
    "road": ("asphalt", "asphalt", "dark asphalt", "worn asphalt"),
    "sidewalk": ("concrete", "pale concrete", "asphalt", "worn asphalt", "brick", "concrete"),
    "building": ("brick", "dark brick", "concrete", "pale concrete", "white", "cream", "sandstone",
                 "dark grey", "glass", "brick", "worn asphalt"),
    "wall": ("brick", "concrete", "pale concrete", "dark grey", "cream", "sandstone", "worn asphalt"),
    "fence": ("brown", "dark grey", "dark green", "concrete", "black", "green", "silver"),
    "pole": ("dark grey", "black", "dark green", "silver", "concrete", "worn asphalt"),
    "traffic light": ("black", "dark grey", "dark green", "yellow"),
    "traffic sign": ("yellow", "white", "blue", "red", "green"),
    "vegetation": ("leaf", "dark green", "olive", "green", "grass", "leaf", "dark green", "brown"),
    "terrain": ("grass", "dry grass", "leaf", "olive", "brown", "grass"),
    "person": ("red", "blue", "navy", "black", "white", "cream", "dark grey", "green", "yellow",
               "concrete", "brown", "asphalt"),
    "rider": ("red", "black", "blue", "navy", "silver", "white", "orange", "yellow", "dark grey"),
    "car": ("white", "black", "silver", "dark grey", "red", "blue", "navy", "green", "yellow",
            "worn asphalt", "silver", "white", "black", "asphalt"),
    "truck": ("white", "concrete", "red", "blue", "green", "yellow", "silver", "white"),
    "bus": ("red", "white", "blue", "green", "yellow", "red"),
    "train": ("silver",),
    "motorcycle": ("black", "red", "silver"),
    "bicycle": ("black", "red", "blue", "silver", "dark green", "white", "yellow"),
}
TRUNK = ("brown", "dark grey", "worn asphalt", "dark brick")   # vegetation thinner than TRUNK_RADIUS_M
TRUNK_RADIUS_M = 0.4
SKIES = (((96, 150, 226), (198, 214, 232)),              # (zenith, horizon): clear
         ((140, 176, 218), (214, 220, 228)),             # hazy
         ((166, 172, 182), (206, 208, 214)))             # overcast
HAZE_M = (900.0, 450.0, 600.0)                           # their haze distances (x 0.8-1.2 per drive)
AMBIENT = 0.45                                           # share of light that does not come from the sun
_WIDTH = max(len(p) for p in PALETTES.values())
_TABLE = np.zeros((256, _WIDTH, 3))                      # class x palette entry (cycled) -> colour
_COUNT = np.ones(256, np.int64)
for _name, _pal in PALETTES.items():
    _TABLE[TRAIN_ID[_name]] = [MATERIALS[_pal[k % len(_pal)]] for k in range(_WIDTH)]
    _COUNT[TRAIN_ID[_name]] = len(_pal)
_TRUNK = np.array([MATERIALS[m] for m in TRUNK], np.float64)
_MASK = (1 << 64) - 1


def unit_hash(ids: np.ndarray, seed: int, salt) -> np.ndarray:
    """Uniform draws in [0, 1), one per (id, salt) (broadcast): splitmix64 of (id, seed, salt),
    so an object (or block) gets the same draws in every frame and camera of a drive, and other
    drives others."""
    with np.errstate(over="ignore"):
        key = (np.uint64((int(seed) * 0x632BE59BD9B4E019 + 1) & _MASK)
               + np.asarray(salt).astype(np.uint64) * np.uint64(0x2545F4914F6CDD1D))
        x = np.asarray(ids).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15) + key
        x ^= x >> np.uint64(30)
        x *= np.uint64(0xBF58476D1CE4E5B9)
        x ^= x >> np.uint64(27)
        x *= np.uint64(0x94D049BB133111EB)
        x ^= x >> np.uint64(31)
    return (x >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def materials(ids: np.ndarray, train_id: np.ndarray, seed: int, trunk: np.ndarray | None = None,
              jitter: float = 0.16) -> np.ndarray:
    """Base colour (n, 3) float of objects (or ground squares) `ids` of classes `train_id`: a
    material of the class's palette, a brightness jitter (x 1 +- jitter / 2) and a slight tint
    per channel (+-3 %). `trunk` marks vegetation drawn from the trunk palette."""
    ids = np.asarray(ids, np.int64)
    tid = np.asarray(train_id, np.int64)
    u = unit_hash(ids[:, None], seed, np.arange(1, 7)[None, :])       # (n, 6) draws
    base = _TABLE[tid, (u[:, 0] * _COUNT[tid]).astype(np.int64)]
    if trunk is not None and trunk.any():
        base[trunk] = _TRUNK[(u[trunk, 1] * len(_TRUNK)).astype(np.int64)]
    bright = 1.0 + jitter * (u[:, 2] - 0.5)
    return base * (bright[:, None] * (0.97 + 0.06 * u[:, 3:6]))


_PER_WORLD: dict[tuple[int, int, str], tuple[weakref.ref, object]] = {}


def per_world(world: World, seed: int, name: str, make: Callable[[World, int], object]):
    """make(world, seed), computed once per (world object, seed, name) in a process: the
    objects' materials and windows do not change from frame to frame (the entry goes when the
    world does)."""
    key = (id(world), int(seed), name)
    hit = _PER_WORLD.get(key)
    if hit is None or hit[0]() is not world:
        hit = (weakref.ref(world), make(world, seed))
        for a in hit[1] if isinstance(hit[1], tuple) else (hit[1],):
            _frozen(a)
        _PER_WORLD[key] = hit
        weakref.finalize(world, _PER_WORLD.pop, key, None)
    return hit[1]


@lru_cache(maxsize=256)
def ground_colours(keys: tuple[int, ...], train_ids: tuple[int, ...], seed: int) -> np.ndarray:
    """materials of ground squares (keys, trainIds), cached: consecutive frames see the same
    blocks."""
    return _frozen(materials(np.array(keys, np.int64), np.array(train_ids, np.int64), seed))


def _object_colours(world: World, seed: int) -> np.ndarray:
    k = np.arange(len(world.train_id))
    tid = world.train_id.astype(np.int64)
    return materials(k, tid, seed, (tid == TRAIN_ID["vegetation"]) & (world.radius < TRUNK_RADIUS_M))


def object_colours(world: World, seed: int) -> np.ndarray:
    """Base colour (K, 3) float of every object of `world` (materials; trunks: vegetation
    thinner than TRUNK_RADIUS_M), computed once per world and seed."""
    return per_world(world, seed, "colours", _object_colours)


def _frozen(a: np.ndarray) -> np.ndarray:
    """a, read-only (cached arrays are shared by every frame)."""
    a.setflags(write=False)
    return a


@lru_cache(maxsize=64)
def sun(seed: int) -> np.ndarray:
    """Unit vector (world NED) towards the drive's sun: any azimuth, 25-55 degrees up."""
    u = unit_hash(np.zeros(2, np.int64), seed, np.array([10, 11]))
    az, el = 2 * np.pi * u[0], np.radians(25 + 30 * u[1])
    return _frozen(np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)]))


def shade(n_w: np.ndarray, to_sun: np.ndarray) -> np.ndarray:
    """Brightness of faces with world normals n_w (n, 3) relative to the flat ground's: an
    ambient term that faces looking down get less of (undersides of canopies, signs) plus
    Lambert's cosine towards the sun."""
    def light(n: np.ndarray) -> np.ndarray:
        return AMBIENT * (0.75 - 0.25 * n[..., 2]) + (1 - AMBIENT) * np.clip(n @ to_sun, 0, 1)
    return light(n_w) / light(np.array([0.0, 0.0, -1.0]))


def to_rgb(colour: np.ndarray) -> np.ndarray:
    """Float colours -> uint8, rounded and clipped."""
    return np.clip(np.round(colour), 0, 255).astype(np.uint8)


@lru_cache(maxsize=64)
def sky_colours(seed: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The drive's (zenith, horizon) colours (clear, hazy or overcast) and haze distance (m)."""
    u = unit_hash(np.zeros(2, np.int64), seed, np.array([12, 13]))
    k = int(u[0] * len(SKIES))
    zenith, horizon = (_frozen(np.array(c, np.float64)) for c in SKIES[k])
    return zenith, horizon, HAZE_M[k] * (0.8 + 0.4 * u[1])


def sky_rows(R_wc: np.ndarray, fy: float, cy: float, height: int, seed: int) -> np.ndarray:
    """Sky colour (height, 3) uint8 per image row: from the drive's horizon colour to its
    zenith colour by the elevation of the row's ray through the image's centre column (lighter
    near the horizon)."""
    zenith, horizon, _ = sky_colours(seed)
    v = (np.arange(height) - cy) / fy                      # the ray (1, 0, v) in the camera frame
    x, y, z = (R_wc[i, 0] + R_wc[i, 2] * v for i in range(3))
    t = np.clip(np.arctan2(-z, np.hypot(x, y)) / np.radians(35.0), 0.0, 1.0) ** 0.7
    return to_rgb(horizon + t[:, None] * (zenith - horizon))


def haze(depth_m: np.ndarray, seed: int) -> np.ndarray:
    """Share (0..256, int) of the horizon colour in a surface seen depth_m (camera x, m) away:
    aerial perspective, 1 - exp(-depth / the drive's haze distance)."""
    return np.round(256 * -np.expm1(-np.maximum(depth_m, 0.0) / sky_colours(seed)[2])).astype(np.int64)


def horizon(seed: int) -> np.ndarray:
    """The drive's horizon colour (3,) uint8: the haze's."""
    return to_rgb(sky_colours(seed)[1])


def hazed(colour: np.ndarray, share: np.ndarray, seed: int) -> np.ndarray:
    """uint8 colours (n, 3) mixed with the horizon colour by share / 256 (as the kernel does)."""
    h = horizon(seed).astype(np.int64)
    c = colour.astype(np.int64)
    return ((c * (256 - share[:, None]) + h * share[:, None] + 128) >> 8).astype(np.uint8)


# Sensor noise: read noise, round(N(0, NOISE_DN)) per pixel, from a per-camera tile of NOISE_TILE
# (rows, columns) shifted by a per-frame offset. The tile keeps the PNGs small: zlib (32 KB
# window) matches a flat region's row against the row NOISE_TILE[0] = 2 rows up (the same
# Bayer colours, the same noise) and against itself NOISE_TILE[1] bytes back, as it matched the
# period-2 mosaic of a flat colour before: 16 x 64 tiles made 5x larger files, 2 x 64 ~1.7x.
NOISE_TILE = (2, 32)
NOISE_DN = 1.6


@lru_cache(maxsize=16)
def _tile(seed: int, camera: str) -> np.ndarray:
    z = rng_for(seed, "sim", "camera noise", camera).normal(0.0, NOISE_DN, NOISE_TILE)
    return _frozen(np.clip(np.round(z), -8, 8).astype(np.int8))


def sensor_noise(seed: int, camera: str, t_us: int) -> Noise:
    """The noise of camera's frame at t_us: the camera's tile (from (seed, camera)) at an
    offset drawn from (seed, camera, t_us)."""
    dy, dx = rng_for(seed, "sim", "camera noise", camera, str(int(t_us))).integers(0, NOISE_TILE)
    return Noise(tile=_tile(int(seed), camera), dy=int(dy), dx=int(dx))
