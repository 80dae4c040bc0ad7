"""Offscreen rendering of a CubeTouch state: a pure function of (agent xy, cube xy, cube angle).

Drawn with PIL at the world's 512 x 512 px (white background, the four cubes as filled
rotated squares in pure blue / red / green / yellow, the agent as a black disc on top), then
reduced to the requested size by area averaging (PIL's BOX filter), which antialiases. No
display, no pygame. The dataset never stores images: models render them from the stored
states with these same functions.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from PIL import Image, ImageDraw

from ldmg.benchmarks.cubetouch.sim.constants import (
    AGENT_RADIUS,
    AGENT_RGB,
    BACKGROUND_RGB,
    CUBE_HALF_DIAGONAL,
    CUBE_NAMES,
    CUBE_RGB,
    CUBE_SIZE,
    WORLD,
)

__all__ = ["cube_corners", "render_batch", "render_state"]

_LOCAL_CORNERS = 0.5 * CUBE_SIZE * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)


def cube_corners(cube_xy: np.ndarray, cube_angle: np.ndarray) -> np.ndarray:
    """World corners (..., 4, 2) of cubes at ``cube_xy`` (..., 2) rotated by ``cube_angle`` (...)
    (pymunk's convention: world = centre + R(angle) local)."""
    c, s = np.cos(cube_angle)[..., None], np.sin(cube_angle)[..., None]
    lx, ly = _LOCAL_CORNERS[:, 0], _LOCAL_CORNERS[:, 1]
    x = cube_xy[..., 0:1] + c * lx - s * ly
    y = cube_xy[..., 1:2] + s * lx + c * ly
    return np.stack([x, y], axis=-1)


def render_state(
    agent_xy: np.ndarray,
    cube_xy: np.ndarray,
    cube_angle: np.ndarray,
    size: int = 128,
) -> np.ndarray:
    """The scene as a uint8 (size, size, 3) RGB image. Inputs in px / radians."""
    img = Image.new("RGB", (WORLD, WORLD), BACKGROUND_RGB)
    draw = ImageDraw.Draw(img)
    corners = cube_corners(np.asarray(cube_xy, np.float64), np.asarray(cube_angle, np.float64))
    for i, name in enumerate(CUBE_NAMES):
        draw.polygon([tuple(p) for p in corners[i].tolist()], fill=CUBE_RGB[name])
    ax, ay = (float(v) for v in np.asarray(agent_xy, np.float64))
    r = AGENT_RADIUS
    draw.ellipse([ax - r, ay - r, ax + r, ay + r], fill=AGENT_RGB)
    if size != WORLD:
        img = img.resize((size, size), resample=Image.Resampling.BOX)
    return np.asarray(img, dtype=np.uint8)


# The fast renderer's palette: 0 background, 1..4 the cubes, 5 the agent. It draws colour k
# as the shift FIELD k: to BOX-reduce, 1 << FIELD k summed over f <= MAX_FACTOR pixels holds
# in bit field k < 5 how many of them have colour k (uint32: the agent's field overflows
# away; its count is what the others leave).
_PALETTE = np.array([BACKGROUND_RGB, *(CUBE_RGB[n] for n in CUBE_NAMES), AGENT_RGB], np.int32)
_FIELD = 6
_MAX_FACTOR = 1 << (_FIELD - 1)
_SHIFT = [_FIELD * k for k in range(len(_PALETTE))]  # the drawn value of colour k
_AGENT = _SHIFT[-1]
_FIELDS = np.array(_SHIFT[:-1], np.uint32)
# Most px one row or column of the agent disc covers: PIL's ellipse box is inclusive.
_DISC_SPAN = 2 * AGENT_RADIUS + 2
# Most px a cube's box of :func:`_draw_cubes` spans per axis (diagonal + 2 px slack a side).
_CUBE_SPAN = 2 * math.ceil(CUBE_HALF_DIAGONAL) + 4
_CHUNK_PX = 1 << 20  # full-resolution pixels reduced at once (bounds the memory)


def _reduce(idx: np.ndarray, f: int) -> np.ndarray:
    """Drawn pixels (N, H, W) uint8 (colour k as FIELD k) -> their colours BOX-reduced by
    ``f`` (a power of two, <= 32) as PIL's resize does it: (N, H / f, W / f, 3) uint8. Pillow
    resamples horizontally, rounds to 8 bits, then vertically; its 22-bit fixed-point weights
    1 / f are exact, so each pass is (sum + f / 2) >> log2 f."""
    if f == 1:
        index = idx // _FIELD
        return np.stack([np.take(_PALETTE[:, c].astype(np.uint8), index) for c in range(3)], -1)
    n, h, w = idx.shape
    s = f.bit_length() - 1
    sums = np.left_shift(np.uint32(1), idx).reshape(n, h, w // f, f).sum(-1, dtype=np.uint32)
    counts = ((sums[..., None] >> _FIELDS) & np.uint32((1 << _FIELD) - 1)).astype(np.int32)
    # Channel sums: sum_k n_k palette_k with the agent's n_5 = f - sum_{k < 5} n_k.
    rows = counts @ (_PALETTE[:-1] - _PALETTE[-1]) + f * _PALETTE[-1]
    rows = (rows + f // 2) >> s
    cols = rows.reshape(n, h // f, f, w // f, 3).sum(2, dtype=np.int32)
    return ((cols + f // 2) >> s).astype(np.uint8)


def _draw_cubes(
    img: Image.Image, cube_xy: np.ndarray, cube_angle: np.ndarray
) -> tuple[ImageDraw.ImageDraw, np.ndarray]:
    """Draw the cubes (4, 2), (4,) into the blank "L" (WORLD, WORLD) ``img`` (colour k as
    FIELD k) with the polygons of :func:`render_state` (same vertices, same order). Returns
    the drawer and the px boxes (4, 4) = x0, y0, x1, y1 (inclusive, clipped to the world)
    outside which no cube pixel lies."""
    draw = ImageDraw.Draw(img)
    corners = cube_corners(cube_xy, cube_angle)
    for i in range(len(CUBE_NAMES)):
        draw.polygon([tuple(p) for p in corners[i].tolist()], fill=_SHIFT[i + 1])
    # PIL rounds the vertices to integers and fills inside them; one px of slack each way.
    lo, hi = np.floor(corners.min(1)) - 1, np.ceil(corners.max(1)) + 1
    boxes = np.clip(np.concatenate([lo, hi], axis=1), 0, WORLD - 1).astype(np.int64)
    return draw, boxes


@functools.cache
def _disc_windows(w: int, h: int, p: int) -> np.ndarray:
    """PIL's filled ellipse in the integer box (m, m, m + w, m + h) of a blank (3m, 3m)
    canvas, m = max(p, disc span), as its (p, p) windows (2m + 1, 2m + 1, p, p) bool: window
    (m - y0, m - x0), clipped to [0, 2m], is the disc with box corner (x0, y0) in a (p, p)
    patch. PIL truncates the box to integers and its raster is then translation invariant,
    so this is the agent disc wherever it is."""
    m = max(p, _DISC_SPAN)
    img = Image.new("L", (3 * m, 3 * m), 0)
    ImageDraw.Draw(img).ellipse([m, m, m + w, m + h], fill=1)
    return np.lib.stride_tricks.sliding_window_view(np.asarray(img).astype(bool), (p, p))


def _pack(rows: np.ndarray) -> np.ndarray:
    """Small integers (N, K), K <= 4, |value| < 2 ** 15 -> one uint64 key per row (N,)."""
    biased = (rows + (1 << 15)).astype(np.uint64)
    return sum((biased[:, j] << np.uint64(16 * j) for j in range(rows.shape[1])), np.uint64(0))


def _disc_blocks(blocks: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Drawn blocks (N, f, f) with the agent discs of integer boxes ``boxes``
    (N, 4) = x0, y0, x1, y1 in block px drawn in, each reduced to one output pixel (N, 3)."""
    n, f = blocks.shape[:2]
    m = max(f, _DISC_SPAN)
    corner = np.clip(m - boxes[:, :2], 0, 2 * m)  # a disc off the block: a blank window
    extent = boxes[:, 2:] - boxes[:, :2]
    _, first, kind = np.unique(_pack(extent), return_index=True, return_inverse=True)
    disc = np.empty(blocks.shape, bool)
    for k, (w, h) in enumerate(extent[first].tolist()):
        sel = kind == k
        disc[sel] = _disc_windows(w, h, f)[corner[sel, 1], corner[sel, 0]]
    blocks = blocks.copy()
    np.putmask(blocks, disc, _AGENT)
    step = max(1, _CHUNK_PX // (f * f))
    parts = [_reduce(blocks[s : s + step], f) for s in range(0, n, step)]
    return np.concatenate(parts).reshape(n, 3) if parts else np.zeros((0, 3), np.uint8)


def _span(px: int, f: int, size: int) -> int:
    """Output pixels per axis of a block-aligned window covering any ``px`` consecutive px."""
    return min(size, -(-(f - 1 + px) // f))


def render_batch(
    agent_xy: np.ndarray,
    cube_xy: np.ndarray,
    cube_angle: np.ndarray,
    size: int = 128,
) -> np.ndarray:
    """:func:`render_state` over a batch, pixel for pixel: (B, 2), (B, 4, 2), (B, 4) ->
    (B, size, size, 3) uint8.

    An output pixel is the BOX average of an f x f block (f = WORLD / size). Frames are
    grouped by cube configuration; each distinct one is drawn once without the agent (PIL
    polygons into palette indices) and reduced in the block-aligned region around each
    cube. Each frame then recomputes only the output pixels whose block its agent disc
    touches: from the background's block with PIL's disc raster set in where the block is
    in a cube's region, else (a blank block) once per batch and place of the disc in the
    block. Sizes with WORLD / size not a power of two, or under 16, go frame by frame
    through :func:`render_state`.
    """
    agent_xy = np.ascontiguousarray(np.asarray(agent_xy, np.float64).reshape(-1, 2))
    cube_xy = np.ascontiguousarray(np.asarray(cube_xy, np.float64).reshape(-1, 4, 2))
    cube_angle = np.ascontiguousarray(np.asarray(cube_angle, np.float64).reshape(-1, 4))
    n = len(agent_xy)
    out = np.empty((n, size, size, 3), dtype=np.uint8)
    f = WORLD // size
    if n == 0 or WORLD % size or f & (f - 1) or f > _MAX_FACTOR:
        for b in range(n):
            out[b] = render_state(agent_xy[b], cube_xy[b], cube_angle[b], size)
        return out
    n_cubes, nc = len(CUBE_NAMES), _span(_CUBE_SPAN, f, size)

    # Backgrounds: one per distinct cube configuration (found among the first frames of
    # runs of equal ones), drawn on one reused canvas.
    keys = np.concatenate([cube_xy.reshape(n, 8), cube_angle], axis=1)
    run = np.ones(n, bool)
    run[1:] = (keys[1:] != keys[:-1]).any(1)
    starts = np.flatnonzero(run)
    _, first, group = np.unique(keys[starts], axis=0, return_index=True, return_inverse=True)
    first, group = starts[first], group.reshape(-1)[np.cumsum(run) - 1]
    g_count = len(first)
    regions = np.empty((g_count, n_cubes, nc * f, nc * f), np.uint8)
    region_block = np.empty((g_count, n_cubes, 2), np.int64)  # top-left block (x, y)
    cube_blocks = np.empty((g_count, n_cubes, 4), np.int64)  # blocks x0, y0, x1, y1
    canvas = Image.new("L", (WORLD, WORLD), 0)
    q = nc * f
    for g, b in enumerate(first):
        draw, boxes = _draw_cubes(canvas, cube_xy[b], cube_angle[b])
        drawn = np.asarray(canvas)
        cube_blocks[g] = boxes // f
        region_block[g] = np.minimum(cube_blocks[g, :, :2], size - nc)
        for i, (x, y) in enumerate((region_block[g] * f).tolist()):
            regions[g, i] = drawn[y : y + q, x : x + q]
        for box in boxes.tolist():
            draw.rectangle(box, fill=0)
    # Each background goes into its first frame, then into the runs of its frames.
    out[first] = np.broadcast_to(np.array(BACKGROUND_RGB, np.uint8), (size, size, 3)).copy()
    reduced = _reduce(regions.reshape(-1, q, q), f).reshape(g_count, n_cubes, nc, nc, 3)
    for b, blocks, parts in zip(first.tolist(), region_block.tolist(), reduced, strict=True):
        for (x, y), part in zip(blocks, parts, strict=True):
            out[b, y : y + nc, x : x + nc] = part
    ends = [*starts[1:].tolist(), n]
    for s, e, g in zip(starts.tolist(), ends, group[starts].tolist(), strict=True):
        out[s:e] = out[first[g]]

    # The agent: every (frame, output pixel) whose block the disc's box (PIL truncates the
    # float box of render_state toward zero) touches.
    r = AGENT_RADIUS
    disc = np.trunc(np.concatenate([agent_xy - r, agent_xy + r], axis=1)).astype(np.int64)
    touched = np.floor_divide(disc, f)
    nt = _span(_DISC_SPAN, f, WORLD)
    dy, dx = (a.reshape(-1) for a in np.meshgrid(np.arange(nt), np.arange(nt), indexing="ij"))
    by, bx = touched[:, 1:2] + dy, touched[:, 0:1] + dx  # (B, nt * nt)
    keep = (by <= touched[:, 3:4]) & (bx <= touched[:, 2:3])
    keep &= (by >= 0) & (by < size) & (bx >= 0) & (bx < size)
    if f == 1:  # no reduction: the pixels of the disc itself take the agent's colour
        extent = disc[:, 2:] - disc[:, :2]
        _, first, kind = np.unique(_pack(extent), return_index=True, return_inverse=True)
        for k, (w, h) in enumerate(extent[first].tolist()):
            m = max(nt, _DISC_SPAN)
            keep[kind == k] &= _disc_windows(w, h, nt)[m, m].reshape(-1)
        frame, pair = np.nonzero(keep)
        out[frame, by[frame, pair], bx[frame, pair]] = _PALETTE[-1]
        return out
    frame, pair = np.nonzero(keep)
    by, bx, g = by[frame, pair], bx[frame, pair], group[frame]
    rel = disc[frame] - np.stack([bx, by, bx, by], axis=1) * f  # disc box in block px
    values = np.empty((len(frame), 3), np.uint8)
    cb = cube_blocks[g]  # (M, 4 cubes, 4)
    inside = (
        (bx[:, None] >= cb[..., 0])
        & (bx[:, None] <= cb[..., 2])
        & (by[:, None] >= cb[..., 1])
        & (by[:, None] <= cb[..., 3])
    )
    dirty = inside.any(1)
    # A block in a cube's box: the background's block from that cube's region.
    cube = inside[dirty].argmax(1)
    rb = region_block[g[dirty], cube]
    blocks = regions.reshape(g_count, n_cubes, nc, f, nc, f)[
        g[dirty], cube, by[dirty] - rb[:, 1], :, bx[dirty] - rb[:, 0], :
    ]
    values[dirty] = _disc_blocks(blocks, rel[dirty])
    # Elsewhere a blank block: one per distinct disc box in block px.
    _, first, which = np.unique(_pack(rel[~dirty]), return_index=True, return_inverse=True)
    blank = np.zeros((len(first), f, f), np.uint8)
    values[~dirty] = _disc_blocks(blank, rel[~dirty][first])[which]
    out[frame, by, bx] = values
    return out
