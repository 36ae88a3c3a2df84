"""Procedural textures of the GOI-NAV room, per scene version (paper A.1.1, A.1.3; docs/scene.md).

Task card
    * scene 1 (goinav-v1): a 0.5 m floor tile and a 0.5 m brick tile, repeated; flat wall colours.
      Views 0.5 m apart are bit-identical (docs/scene.md, section "Why scene 2").
    * scene 2 (goinav-v2): one texture over the whole floor (0.4 m tiles, each its own shade, tint and
      grain, under a slow wear pattern; nothing repeats inside the room), one texture per wall (its own
      colour, skirting, and fixed landmarks: doors, windows, posters), and bricks whose shades never
      repeat along a barrier. The brick size, colours and mortar stay those of scene 1 (A.1.3: the
      curtain is visually matched to the barrier).
    * Everything is numpy from fixed seeds: no asset is downloaded or read, and the same version gives
      the same bytes in every process. Each texture is made once per process (``lru_cache``).
UV layout: textures are laid out in world metres (``goinav_sim.scene.box_mesh``); a texture covering
``tile`` metres repeats every ``tile`` metres, so scene 2's room-sized textures never repeat inside it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from goinav_sim import constants as C

_TEXTURE_SEED = 20240613
ROOM_EXTENT_M = 2 * (C.ROOM_HALF + C.WALL_THICKNESS)
"""Side of the floor slab and length of each wall, in metres (the interior plus both walls)."""

TEXTURE_TILE_M = 0.5
"""Scene 1: metres covered by one texture tile (bricks and floor)."""
BRICK_SIZE_M = (0.25, 0.0625)  # (length, course height): 2 bricks x 8 courses per 0.5 m
MORTAR_HALF_M = 0.01
BRICK_BASE = np.array([0.62, 0.25, 0.18])
MORTAR_RGB = np.array([0.78, 0.76, 0.72])


def _rgba(rgb: np.ndarray) -> np.ndarray:
    a = np.concatenate([np.clip(rgb, 0, 1), np.ones(rgb.shape[:2] + (1,))], axis=-1)
    return np.round(a * 255).astype(np.uint8)


def _bricks(u: np.ndarray, v: np.ndarray):
    """Running-bond bricks at world coordinates (u, v) in metres: (mortar mask, brick row, brick column)."""
    row = np.floor(v / BRICK_SIZE_M[1]).astype(int)
    shifted = u / BRICK_SIZE_M[0] + 0.5 * (row % 2)
    col = np.floor(shifted).astype(int)
    fy = v / BRICK_SIZE_M[1] - row
    fx = shifted - col
    jy, jx = MORTAR_HALF_M / BRICK_SIZE_M[1], MORTAR_HALF_M / BRICK_SIZE_M[0]
    mortar = (fy < jy) | (fy > 1 - jy) | (fx < jx) | (fx > 1 - jx)
    return mortar, row, col


@functools.lru_cache(maxsize=1)
def brick_texture(size: int = 256) -> np.ndarray:
    """Scene 1: a seamless 0.5 m brick tile, uint8 (size, size, 4) RGBA.

    Running bond: 2 bricks per course, 8 courses per tile, every other course shifted by half a brick,
    1 cm mortar joints. Each brick gets its own red-brown shade; fine noise adds grain.
    """
    rng = np.random.default_rng([_TEXTURE_SEED, 1])
    y, x = np.mgrid[0:size, 0:size].astype(np.float64) / size * TEXTURE_TILE_M
    courses = int(round(TEXTURE_TILE_M / BRICK_SIZE_M[1]))
    per_course = int(round(TEXTURE_TILE_M / BRICK_SIZE_M[0]))
    mortar, row, col = _bricks(x, y)
    shades = rng.uniform(0.75, 1.1, size=(courses, per_course))
    brick = BRICK_BASE[None, None, :] * shades[row, col % per_course][..., None]
    grain = rng.normal(0.0, 0.03, size=(size, size, 1))
    return _rgba(np.where(mortar[..., None], MORTAR_RGB, brick) + grain)


@functools.lru_cache(maxsize=1)
def floor_texture(size: int = 256) -> np.ndarray:
    """Scene 1: grey floor, 4 x 4 tiles of 0.125 m per 0.5 m texture tile, two shades alternating."""
    rng = np.random.default_rng([_TEXTURE_SEED, 2])
    y, x = np.mgrid[0:size, 0:size].astype(np.float64) / size
    n = 4
    i, j = np.floor(x * n).astype(int), np.floor(y * n).astype(int)
    fx, fy = x * n - i, y * n - j
    grout = (fx < 0.03) | (fx > 0.97) | (fy < 0.03) | (fy > 0.97)
    shade = np.where((i + j) % 2 == 0, 0.62, 0.52)
    rgb = np.stack([shade, shade * 0.98, shade * 0.93], axis=-1) + rng.normal(0, 0.015, (size, size, 1))
    return _rgba(np.where(grout[..., None], 0.3, rgb))


# ---- scene 2 ----------------------------------------------------------------------------------------


def _smooth_noise(rng: np.random.Generator, u: np.ndarray, v: np.ndarray, wavelengths, n: int = 6):
    """A sum of ``n`` random plane waves per wavelength (metres): slow, aperiodic-looking variation."""
    out = np.zeros(np.broadcast(u, v).shape)
    for wl in wavelengths:
        for _ in range(n):
            theta, phase = rng.uniform(0, 2 * np.pi, 2)
            k = 2 * np.pi / (wl * rng.uniform(0.8, 1.25))
            out += np.cos(k * (np.cos(theta) * u + np.sin(theta) * v) + phase)
    return out / np.sqrt(len(wavelengths) * n / 2)


FLOOR_TILE_M = 0.4
"""Scene 2: side of one floor tile (each tile has its own shade, tint and grain)."""


@functools.lru_cache(maxsize=1)
def room_floor_texture(size: int = 1024) -> np.ndarray:
    """Scene 2: the whole floor slab (:data:`ROOM_EXTENT_M` square) in one texture, uint8 RGBA.

    Stone-like tiles of :data:`FLOOR_TILE_M` with 3 mm grout; each tile draws a shade in [0.36, 0.80],
    a warm or cool tint and a grain direction; a slow wear pattern (1.5 to 4 m waves, +-7 %) runs across
    tiles, so no two places of the floor look alike.
    """
    rng = np.random.default_rng([_TEXTURE_SEED, 12])
    y, x = (np.mgrid[0:size, 0:size].astype(np.float64) + 0.5) / size * ROOM_EXTENT_M
    n_tiles = int(np.ceil(ROOM_EXTENT_M / FLOOR_TILE_M))
    i, j = np.floor(x / FLOOR_TILE_M).astype(int), np.floor(y / FLOOR_TILE_M).astype(int)
    fx, fy = x / FLOOR_TILE_M - i, y / FLOOR_TILE_M - j
    shade = rng.uniform(0.36, 0.80, (n_tiles, n_tiles))
    tint = rng.normal(0.0, 0.025, (n_tiles, n_tiles, 3)) + np.array([0.02, 0.0, -0.04])
    angle = rng.uniform(0, np.pi, (n_tiles, n_tiles))
    base = shade[j, i][..., None] * (1.0 + tint[j, i])
    # grain: fine streaks along each tile's own direction (low amplitude, so a few-cm shift of the view
    # changes little while a tile's shade is unmistakable)
    a = angle[j, i]
    along = np.cos(a) * x + np.sin(a) * y
    across = -np.sin(a) * x + np.cos(a) * y
    streak = np.sin(2 * np.pi * across / 0.011 + 3.0 * np.sin(2 * np.pi * along / 0.17))
    grain = 0.008 * streak + rng.normal(0.0, 0.006, (size, size))
    wear = 1.0 + 0.07 * _smooth_noise(rng, x, y, (1.5, 4.0))
    rgb = base * wear[..., None] + grain[..., None]
    g = 0.003 / FLOOR_TILE_M
    grout = (fx < g) | (fx > 1 - g) | (fy < g) | (fy > 1 - g)
    return _rgba(np.where(grout[..., None], 0.40, rgb))


@functools.lru_cache(maxsize=1)
def room_brick_texture(size: int = 1024) -> np.ndarray:
    """Scene 2: bricks over a :data:`ROOM_EXTENT_M` square, uint8 RGBA, no brick shade repeated.

    Scene 1's running bond, mortar, colour and shade range, but every brick of the room draws its own
    shade, so a barrier seen from two places 0.5 m apart no longer looks the same.
    """
    rng = np.random.default_rng([_TEXTURE_SEED, 11])
    y, x = (np.mgrid[0:size, 0:size].astype(np.float64) + 0.5) / size * ROOM_EXTENT_M
    mortar, row, col = _bricks(x, y)
    rows = int(np.ceil(ROOM_EXTENT_M / BRICK_SIZE_M[1])) + 1
    cols = int(np.ceil(ROOM_EXTENT_M / BRICK_SIZE_M[0])) + 2
    shades = rng.uniform(0.75, 1.1, size=(rows, cols))
    brick = BRICK_BASE[None, None, :] * shades[row, col][..., None]
    grain = rng.normal(0.0, 0.03, size=(size, size, 1))
    return _rgba(np.where(mortar[..., None], MORTAR_RGB, brick) + grain)


@dataclass(frozen=True)
class Landmark:
    """A flat feature painted on a wall: ``kind`` in door / window / poster, its span along the wall
    (``s0`` to ``s1`` metres from the wall's centre, in the wall's u direction) and height (``y0`` to
    ``y1`` metres above the floor)."""

    kind: str
    s0: float
    s1: float
    y0: float
    y1: float


@dataclass(frozen=True)
class WallStyle:
    """One wall of scene 2: its paint colour, the tone of its dado tiles, and its landmarks."""

    name: str
    colour: tuple[float, float, float]
    tiles: tuple[float, float, float]
    landmarks: tuple[Landmark, ...]


SKIRTING_M = 0.12
PANEL_TOP_M = 0.95
"""Scene 2's walls carry a dado of tiles from the skirting up to here: the band a camera close to a
wall sees (0.4 to 1.0 m high from 0.3 to 0.6 m away)."""
WALL_STYLES = (
    # +z: the wall the egocentric camera always faces; landmarks spread over its whole length
    WallStyle(
        "wall_+z",
        (0.86, 0.80, 0.66),
        (0.55, 0.66, 0.72),
        (
            Landmark("door", -3.1, -2.2, 0.0, 2.05),
            Landmark("poster", -1.55, -0.85, 1.0, 1.75),
            Landmark("window", 0.1, 1.7, 0.95, 2.05),
            Landmark("poster", 2.35, 2.85, 0.7, 1.5),
            Landmark("poster", 3.25, 3.75, 1.2, 1.7),
        ),
    ),
    WallStyle(
        "wall_+x",
        (0.62, 0.74, 0.62),
        (0.80, 0.74, 0.60),
        (
            Landmark("window", -2.6, -1.2, 0.95, 2.05),
            Landmark("poster", 0.3, 1.1, 0.9, 1.6),
            Landmark("door", 2.3, 3.2, 0.0, 2.05),
        ),
    ),
    WallStyle(
        "wall_-x",
        (0.60, 0.67, 0.82),
        (0.72, 0.58, 0.50),
        (
            Landmark("poster", -3.0, -2.3, 1.05, 1.8),
            Landmark("door", -0.9, 0.0, 0.0, 2.05),
            Landmark("poster", 1.4, 2.0, 0.8, 1.4),
            Landmark("window", 2.6, 3.6, 1.0, 2.0),
        ),
    ),
    WallStyle(
        "wall_-z",
        (0.84, 0.64, 0.58),
        (0.62, 0.70, 0.58),
        (Landmark("door", 1.0, 1.9, 0.0, 2.05), Landmark("poster", -2.0, -1.2, 1.0, 1.7)),
    ),
)
"""Scene 2's walls, keyed by the names ``goinav_sim.scene`` gives them (contract frame: ``wall_+z`` is
the far wall at z = +4)."""


def _paint_landmark(rgb, s, y, lm: Landmark, rng: np.random.Generator) -> None:
    inside = (s >= lm.s0) & (s < lm.s1) & (y >= lm.y0) & (y < lm.y1)
    fs, fy = (s - lm.s0) / (lm.s1 - lm.s0), (y - lm.y0) / (lm.y1 - lm.y0)
    frame = inside & ((s < lm.s0 + 0.05) | (s > lm.s1 - 0.05) | (y > lm.y1 - 0.05) | (y < lm.y0 + 0.05))
    if lm.kind == "door":  # a ledged plank door: boards of varied width and shade, three ledges
        _boards(rgb, s, y, inside, np.array([0.50, 0.33, 0.20]), lm.s0, lm.s1, rng)
        ledges = inside & (np.abs(((y - lm.y0) / 0.7) % 1.0 - 0.4) < 0.07)
        rgb[ledges] = rgb[ledges] * 0.8
        rgb[frame & (y > lm.y0 + 0.05)] = (0.93, 0.92, 0.88)
        handle = inside & (np.abs(fs - 0.85) < 0.03) & (np.abs(y - 1.0) < 0.03)
        rgb[handle] = (0.85, 0.75, 0.3)
    elif lm.kind == "window":
        sky = np.stack([0.55 + 0.25 * fy, 0.72 + 0.18 * fy, 0.92 + 0.05 * fy], axis=-1)
        rgb[inside] = sky[inside]
        mullion = inside & (
            (np.abs(fs - 0.5) * (lm.s1 - lm.s0) < 0.025) | (np.abs(fy - 0.5) * (lm.y1 - lm.y0) < 0.025)
        )
        rgb[frame | mullion] = (0.96, 0.96, 0.95)
    elif lm.kind == "poster":
        palette = rng.uniform(0.1, 0.95, (4, 3))
        pattern = rng.integers(3)
        if pattern == 0:  # bands
            band = np.floor(fy * 4).astype(int) % 4
        elif pattern == 1:  # a disc on a ground
            band = (((fs - 0.5) ** 2 + (fy - 0.55) ** 2) < 0.09).astype(int)
        else:  # a 3 x 3 grid of blocks
            band = (np.floor(fs * 3).astype(int) + 2 * np.floor(fy * 3).astype(int)) % 4
        rgb[inside] = palette[band][inside]
        rgb[frame] = (0.12, 0.12, 0.12)
    else:
        raise ValueError(f"unknown landmark kind {lm.kind!r}")


def _boards(rgb, s, y, mask, wood: np.ndarray, s0: float, s1: float, rng: np.random.Generator) -> None:
    """Paint vertical boards between ``s0`` and ``s1`` where ``mask``: each 0.08 to 0.24 m wide, with
    its own shade and grain, 4 mm dark gaps between them."""
    edges = [s0]
    while edges[-1] < s1:
        edges.append(edges[-1] + rng.uniform(0.08, 0.24))
    edges = np.array(edges)
    board = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(edges) - 2)
    shade = rng.uniform(0.55, 1.40, len(edges))
    phase = rng.uniform(0, 2 * np.pi, len(edges))
    grain = 1 + 0.05 * np.sin(2 * np.pi * (s - edges[board]) / 0.013 + phase[board] + 2 * np.sin(y / 0.21))
    wood_rgb = wood[None, None, :] * (shade[board] * grain)[..., None]
    gap = (s - edges[board] < 0.004) | (edges[board + 1] - s < 0.004)
    wood_rgb[gap] = wood * 0.35
    rgb[mask] = wood_rgb[mask]


DADO_TILE_M = 0.15


def _paint_dado(rgb, s, y, tone: np.ndarray, rng: np.random.Generator) -> None:
    """Glazed wall tiles of :data:`DADO_TILE_M` from the skirting up to :data:`PANEL_TOP_M`, each its
    own shade and tint, under a wooden rail. Scene 2's walls are otherwise plain paint: without this a
    camera close to a wall would see the same paint from everywhere along it."""
    band = (y >= SKIRTING_M) & (y < PANEL_TOP_M)
    u = (s + ROOM_EXTENT_M / 2) / DADO_TILE_M
    v = (y - SKIRTING_M) / DADO_TILE_M
    i, j = np.floor(u).astype(int), np.floor(v).astype(int)
    n_i, n_j = int(np.ceil(ROOM_EXTENT_M / DADO_TILE_M)) + 1, int(np.ceil(C.WALL_HEIGHT / DADO_TILE_M)) + 1
    shade = rng.uniform(0.40, 1.20, (n_j, n_i))
    tint = rng.normal(0.0, 0.06, (n_j, n_i, 3))
    tiles = tone[None, None, :] * shade[j.clip(0), i][..., None] * (1 + tint[j.clip(0), i])
    g = 0.003 / DADO_TILE_M
    grout = ((u - i) < g) | ((u - i) > 1 - g) | ((v - j) < g) | ((v - j) > 1 - g)
    tiles[grout] = (0.72, 0.71, 0.68)
    rgb[band] = tiles[band]
    rail = (y >= PANEL_TOP_M) & (y < PANEL_TOP_M + 0.035)
    rgb[rail] = (0.40, 0.28, 0.18)


@functools.lru_cache(maxsize=4)
def wall_texture(name: str, width: int = 512, height: int = 160) -> np.ndarray:
    """Scene 2: the texture of wall ``name`` (one of :data:`WALL_STYLES`), uint8 (height, width, 4).

    Row 0 is the floor (v = 0); column c holds u = c / width, where u = (s / :data:`ROOM_EXTENT_M`) mod 1
    and s is the wall coordinate of ``goinav_sim.scene.box_mesh`` (world metres from the room centre).
    Paint with a slow mottle, a dark wood skirting of :data:`SKIRTING_M`, and the wall's landmarks.
    """
    styles = {w.name: (n, w) for n, w in enumerate(WALL_STYLES)}
    if name not in styles:
        raise ValueError(f"unknown wall {name!r}; walls are {sorted(styles)}")
    n, style = styles[name]
    rng = np.random.default_rng([_TEXTURE_SEED, 20 + n])
    r, c = np.mgrid[0:height, 0:width].astype(np.float64) + 0.5
    y = r / height * C.WALL_HEIGHT
    s = ((c / width + 0.5) % 1.0 - 0.5) * ROOM_EXTENT_M  # texture column -> wall coordinate
    mottle = 1.0 + 0.035 * _smooth_noise(rng, s, y, (0.8, 2.5)) + rng.normal(0, 0.012, s.shape)
    rgb = np.array(style.colour)[None, None, :] * mottle[..., None]
    _paint_dado(rgb, s, y, np.array(style.tiles), rng)
    for lm in style.landmarks:
        _paint_landmark(rgb, s, y, lm, rng)
    skirting = y < SKIRTING_M
    rgb[skirting] = (
        np.array([0.33, 0.22, 0.14]) * (1 + 0.05 * np.sin(2 * np.pi * s[skirting] / 0.9))[..., None]
    )
    rgb[(y >= SKIRTING_M) & (y < SKIRTING_M + 0.015)] = (0.22, 0.15, 0.10)
    return _rgba(rgb)
