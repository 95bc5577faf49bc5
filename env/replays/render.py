"""Pictures of a game: a text board with a status line, RGB tile drawings, and our own PNG
and animated-GIF encoders (no imaging library: the formats are small enough to write here).

``render_text(state)`` uses the `env.ascii` legend; ``render_rgb(state)`` draws one
``cell_px`` square tile per cell (rigid and wooden walls, bombs whose red fill rises as their
fuse burns down, flames, the three power-ups, and the agents in four colours, an agent standing
on its bomb drawn over it). ``write_png`` and ``write_gif`` take ``[H, W, 3]`` uint8 arrays.
"""
from __future__ import annotations

import os
import struct
import sys
import time
import zlib
from functools import lru_cache
from typing import IO, Iterable

import numpy as np

from ..ascii import CODE_TO_CHAR
from ..constants import (AGENT0, BOMB, DEFAULT_BOMB_LIFE, EXTRA_BOMB, FLAMES, FOG, INCR_RANGE,
                        KICK, NEW_FLAME_LIFE, PASSAGE, RIGID, WOOD)
from ..observe import observe
from ..state import State

# ----------------------------------------------------------------------------------------
# Text

_RESET = "\x1b[0m"
_ANSI = {
    RIGID: "\x1b[90m", WOOD: "\x1b[33m", BOMB: "\x1b[1;37;40m", FLAMES: "\x1b[1;31m",
    FOG: "\x1b[2m", EXTRA_BOMB: "\x1b[1;36m", INCR_RANGE: "\x1b[1;33m", KICK: "\x1b[1;35m",
    AGENT0: "\x1b[1;41;97m", AGENT0 + 1: "\x1b[1;44;97m", AGENT0 + 2: "\x1b[1;42;97m",
    AGENT0 + 3: "\x1b[1;45;97m",
}


def status_line(state: State) -> str:
    """``step 12/800 | A0 ammo 1 blast 2 | A1 dead kick ...``: what the board cannot show."""
    parts = [f"step {state.step_count}/{state.config.max_steps}"]
    for a in state.agents:
        text = f"A{a.id} " + (f"ammo {a.ammo} blast {a.blast_strength}" if a.alive else "dead")
        if a.can_kick:
            text += " kick"
        parts.append(text)
    return " | ".join(parts)


def _board_seen(state: State, view_of: int | None) -> bytes:
    """The true board, or what agent ``view_of`` sees of it (fog outside its view window in
    partially observable configs, exactly as its observation shows)."""
    if view_of is None:
        return state.board
    if not 0 <= view_of < len(state.agents):  # also where the view is the whole board
        raise ValueError(f"view_of={view_of} is not an agent of this game")
    if not state.config.partially_observable:
        return state.board
    return observe(state, view_of)["board"].tobytes()


def render_text(state: State, color: bool = False, view_of: int | None = None) -> str:
    """The board, one character per cell (the `env.ascii` legend), then the status line.

    With ``color`` each non-passage cell gets an ANSI colour (agents on a coloured
    background), for a terminal. ``view_of`` draws what that agent sees (fog in ``team``)."""
    n = state.config.board_size
    board = _board_seen(state, view_of)
    rows = []
    for r in range(n):
        codes = board[r * n:(r + 1) * n]
        if color:
            rows.append("".join(_ANSI[c] + CODE_TO_CHAR[c] + _RESET if c in _ANSI
                                else CODE_TO_CHAR[c] for c in codes))
        else:
            rows.append("".join(CODE_TO_CHAR[c] for c in codes))
    return "\n".join(rows) + "\n" + status_line(state)


def animate_text(states: Iterable[State], delay: float = 0.1, out: IO[str] | None = None,
                 color: bool | None = None, view_of: int | None = None) -> int:
    """Draw each state over the previous one in a terminal, ``delay`` seconds apart.
    Colour defaults to whether ``out`` is a terminal. Returns the number of frames drawn."""
    out = out if out is not None else sys.stdout
    if color is None:
        color = hasattr(out, "isatty") and out.isatty()
    count = 0
    for state in states:
        if count:
            time.sleep(delay)
        # Home the cursor and clear below it, so frames overwrite instead of scrolling.
        out.write("\x1b[H\x1b[J" + render_text(state, color=color, view_of=view_of) + "\n")
        out.flush()
        count += 1
    return count


# ----------------------------------------------------------------------------------------
# RGB tiles

PASSAGE_RGB = (214, 222, 196)
GRID_RGB = (196, 205, 176)
RIGID_RGB = (86, 88, 98)
RIGID_LIGHT_RGB = (132, 135, 148)
RIGID_DARK_RGB = (52, 53, 60)
WOOD_RGB = (168, 116, 62)
WOOD_GRAIN_RGB = (122, 80, 38)
BOMB_RGB = (24, 24, 28)
BOMB_FUSE_RGB = (230, 40, 30)
FLAME_OUTER_RGB = (236, 92, 20)
FLAME_INNER_RGB = (255, 214, 60)
FLAME_OLD_RGB = (246, 150, 70)
FOG_RGB = (150, 150, 150)
FOG_HATCH_RGB = (120, 120, 120)
EXTRA_BOMB_RGB = (40, 160, 170)
INCR_RANGE_RGB = (235, 185, 20)
KICK_RGB = (200, 90, 200)
GLYPH_RGB = (20, 20, 24)
AGENT_RGB = ((222, 44, 44), (40, 90, 226), (32, 160, 60), (130, 60, 200))
OUTLINE_RGB = (250, 250, 250)
EYE_RGB = (16, 16, 16)


def _grid(px: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates in [0, 1) across a tile: ``(y, x)``, each [px, px]."""
    c = (np.arange(px) + 0.5) / px
    return np.meshgrid(c, c, indexing="ij")


def _passage(px: int) -> np.ndarray:
    tile = np.empty((px, px, 3), np.uint8)
    tile[:] = PASSAGE_RGB
    # A faint grid line on two edges keeps cells countable on an open board.
    tile[-1, :] = GRID_RGB
    tile[:, -1] = GRID_RGB
    return tile


def _disc(px: int, cy: float, cx: float, radius: float) -> np.ndarray:
    y, x = _grid(px)
    return (y - cy) ** 2 + (x - cx) ** 2 <= radius ** 2


def _bomb_onto(tile: np.ndarray, life: int, radius: float = 0.36) -> None:
    """A dark disc; the fraction of it filled red from the bottom is how far its fuse has
    burnt (life 9: a sliver, life 1: nearly full), so the danger reads at a glance."""
    px = tile.shape[0]
    y, x = _grid(px)
    body = _disc(px, 0.55, 0.5, radius)
    tile[body] = BOMB_RGB
    burnt = (DEFAULT_BOMB_LIFE + 1 - min(max(life, 1), DEFAULT_BOMB_LIFE)) / (DEFAULT_BOMB_LIFE + 1)
    top = 0.55 + radius - 2 * radius * burnt
    inner = _disc(px, 0.55, 0.5, radius * 0.72) & (y >= top)
    tile[inner] = BOMB_FUSE_RGB
    # The fuse: a short stalk up and to the right of the body.
    fuse = (np.abs(x - y - (0.62 - 0.22)) < 0.06) & (y > 0.08) & (y < 0.55 - radius + 0.04) \
        & (x > 0.5)
    tile[fuse] = (200, 170, 110)


@lru_cache(maxsize=256)
def _tile(kind: str, arg: int, px: int) -> np.ndarray:
    """One tile, cached per (kind, argument, size); callers must not write into it."""
    tile = _passage(px)
    y, x = _grid(px)
    if kind == "rigid":
        tile[:] = RIGID_RGB
        edge = max(1, px // 8)
        tile[:edge, :] = RIGID_LIGHT_RGB
        tile[:, :edge] = RIGID_LIGHT_RGB
        tile[-edge:, :] = RIGID_DARK_RGB
        tile[:, -edge:] = RIGID_DARK_RGB
    elif kind == "wood":
        tile[:] = WOOD_RGB
        # Planks: three dark grain lines and a staggered joint, unlike the bevelled rigid.
        for row in (0.0, 1 / 3, 2 / 3):
            tile[(y >= row) & (y < row + 1.0 / px + 0.04)] = WOOD_GRAIN_RGB
        tile[(np.abs(x - 0.5) < 0.04) & (y > 1 / 3) & (y < 2 / 3)] = WOOD_GRAIN_RGB
        tile[(np.abs(x - 0.2) < 0.04) & (y > 2 / 3)] = WOOD_GRAIN_RGB
        tile[(np.abs(x - 0.8) < 0.04) & (y < 1 / 3)] = WOOD_GRAIN_RGB
    elif kind == "bomb":
        life, direction = arg % 16, arg // 16
        _bomb_onto(tile, life)
        if direction:
            # A rolling bomb: a white wedge on the side it is heading to.
            along = {1: 1 - y, 2: y, 3: 1 - x, 4: x}[direction]
            across = x if direction in (1, 2) else y
            tile[(along > 0.70) & (np.abs(across - 0.5) < (0.99 - along) * 0.9)] = OUTLINE_RGB
    elif kind == "flames":
        # Newest flames (life 2) burn hottest; the last step's flames are paler.
        outer = FLAME_OUTER_RGB if arg >= NEW_FLAME_LIFE else FLAME_OLD_RGB
        tile[:] = outer
        diamond = np.abs(x - 0.5) + np.abs(y - 0.55) < (0.34 if arg >= NEW_FLAME_LIFE else 0.22)
        tile[diamond] = FLAME_INNER_RGB
    elif kind == "fog":
        tile[:] = FOG_RGB
        tile[((np.arange(px)[:, None] + np.arange(px)[None, :]) % max(3, px // 4)) == 0] = \
            FOG_HATCH_RGB
    elif kind in ("extra_bomb", "incr_range", "kick"):
        badge = (np.abs(x - 0.5) < 0.38) & (np.abs(y - 0.5) < 0.38)
        colour = {"extra_bomb": EXTRA_BOMB_RGB, "incr_range": INCR_RANGE_RGB,
                  "kick": KICK_RGB}[kind]
        tile[badge] = colour
        if kind == "extra_bomb":
            tile[_disc(px, 0.58, 0.44, 0.19)] = GLYPH_RGB  # one more bomb: a bomb and a plus
            plus = ((np.abs(x - 0.72) < 0.05) & (np.abs(y - 0.3) < 0.15)) | \
                   ((np.abs(y - 0.3) < 0.05) & (np.abs(x - 0.72) < 0.15))
            tile[plus] = OUTLINE_RGB
        elif kind == "incr_range":
            plus = ((np.abs(x - 0.5) < 0.07) & (np.abs(y - 0.5) < 0.26)) | \
                   ((np.abs(y - 0.5) < 0.07) & (np.abs(x - 0.5) < 0.26))
            tile[plus] = GLYPH_RGB  # a longer blast
        else:
            arrow = (x > 0.26) & (x < 0.74) & (np.abs(y - 0.5) < (0.74 - x) * 0.6)
            tile[arrow] = GLYPH_RGB  # a push
    elif kind == "agent" or kind == "agent_on_bomb":
        agent_id, life = arg % 4, arg // 4
        radius = 0.40
        if kind == "agent_on_bomb":
            _bomb_onto(tile, life, radius=0.44)
            radius = 0.30
        tile[_disc(px, 0.5, 0.5, radius + 0.06)] = OUTLINE_RGB
        tile[_disc(px, 0.5, 0.5, radius)] = AGENT_RGB[agent_id]
        for ex in (0.5 - radius * 0.4, 0.5 + radius * 0.4):
            tile[_disc(px, 0.5 - radius * 0.25, ex, max(radius * 0.16, 0.6 / px))] = EYE_RGB
    elif kind != "passage":
        raise ValueError(f"no tile for {kind!r}")
    tile.setflags(write=False)
    return tile


_STATIC_KINDS = {PASSAGE: "passage", RIGID: "rigid", WOOD: "wood", FOG: "fog",
                 EXTRA_BOMB: "extra_bomb", INCR_RANGE: "incr_range", KICK: "kick", 9: "passage"}


def render_rgb(state: State, cell_px: int = 16, view_of: int | None = None) -> np.ndarray:
    """The board as an ``[n * cell_px, n * cell_px, 3]`` uint8 image; with ``view_of``, as
    that agent sees it (fogged cells hatched grey)."""
    if cell_px < 4:
        raise ValueError(f"cell_px must be at least 4, got {cell_px}")
    n = state.config.board_size
    bomb_life = {b.position: b.life for b in state.bombs}
    bomb_direction = {b.position: b.moving_direction for b in state.bombs}
    flame_life: dict[int, int] = {}
    for f in state.flames:
        flame_life[f.position] = max(f.life, flame_life.get(f.position, 0))
    tiles = []
    for cell, code in enumerate(_board_seen(state, view_of)):
        if code in _STATIC_KINDS:
            tiles.append(_tile(_STATIC_KINDS[code], 0, cell_px))
        elif code == BOMB:
            life = min(bomb_life.get(cell, DEFAULT_BOMB_LIFE), 15)
            tiles.append(_tile("bomb", life + 16 * bomb_direction.get(cell, 0), cell_px))
        elif code == FLAMES:
            tiles.append(_tile("flames", flame_life.get(cell, NEW_FLAME_LIFE), cell_px))
        elif AGENT0 <= code <= AGENT0 + 3:
            agent_id = code - AGENT0
            if cell in bomb_life:
                tiles.append(_tile("agent_on_bomb", agent_id + 4 * bomb_life[cell], cell_px))
            else:
                tiles.append(_tile("agent", agent_id, cell_px))
        else:
            raise ValueError(f"cell {state.rc(cell)} has board code {code}, not a known item")
    # [n*n, px, px, 3] -> [n, n, px, px, 3] -> [n, px, n, px, 3] -> [H, W, 3]
    stack = np.stack(tiles).reshape(n, n, cell_px, cell_px, 3)
    return np.ascontiguousarray(stack.transpose(0, 2, 1, 3, 4)).reshape(n * cell_px,
                                                                       n * cell_px, 3)


# ----------------------------------------------------------------------------------------
# PNG


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an [H, W, 3] uint8 image, got {rgb.dtype} {rgb.shape}")
    if rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise ValueError("image has no pixels")
    if rgb.shape[0] > 0xFFFF or rgb.shape[1] > 0xFFFF:
        raise ValueError(f"image {rgb.shape[:2]} too large")
    return np.ascontiguousarray(rgb)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(
        ">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(rgb: np.ndarray) -> bytes:
    """An 8-bit RGB PNG: every scanline with filter type 0 (none), deflated by zlib."""
    rgb = _check_rgb(rgb)
    h, w, _ = rgb.shape
    rows = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # depth 8, colour type 2 (RGB)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
            + _png_chunk(b"IDAT", zlib.compress(rows.tobytes(), 9)) + _png_chunk(b"IEND", b""))


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write ``rgb`` ([H, W, 3] uint8) as a PNG file."""
    data = encode_png(rgb)
    with open(path, "wb") as f:
        f.write(data)


# ----------------------------------------------------------------------------------------
# Animated GIF


def _palette_indices(patch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(palette [k, 3] uint8, indices [h, w] uint8)`` for a patch. Exact when the patch has
    at most 256 colours (all our renders); otherwise a uniform 3-3-2 palette, which is lossy."""
    flat = patch.reshape(-1, 3).astype(np.uint32)
    packed = (flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2]
    colours, inverse = np.unique(packed, return_inverse=True)
    if len(colours) <= 256:
        palette = np.stack([(colours >> 16) & 255, (colours >> 8) & 255, colours & 255], axis=1)
        return palette.astype(np.uint8), inverse.reshape(patch.shape[:2]).astype(np.uint8)
    r, g, b = flat[:, 0] >> 5, flat[:, 1] >> 5, flat[:, 2] >> 6
    idx = (r << 5) | (g << 2) | b
    levels = np.arange(256)
    palette = np.stack([((levels >> 5) & 7) * 255 // 7, ((levels >> 2) & 7) * 255 // 7,
                        (levels & 3) * 255 // 3], axis=1)
    return palette.astype(np.uint8), idx.reshape(patch.shape[:2]).astype(np.uint8)


def lzw_encode(indices: bytes, min_code_size: int) -> bytes:
    """GIF's variable-width LZW (codes LSB first, width min_code_size + 1 .. 12 bits); a clear
    code starts the stream and is sent again whenever the 4096-entry table fills."""
    clear = 1 << min_code_size
    end = clear + 1
    out = bytearray()
    acc = 0
    nbits = 0
    width = min_code_size + 1

    def emit(code: int) -> None:
        nonlocal acc, nbits
        acc |= code << nbits
        nbits += width
        while nbits >= 8:
            out.append(acc & 255)
            acc >>= 8
            nbits -= 8

    emit(clear)
    table: dict[int, int] = {}
    next_code = end + 1
    if not indices:
        emit(end)
        return bytes(out) + (bytes([acc]) if nbits else b"")
    prefix = indices[0]
    for symbol in indices[1:]:
        # The key packs (prefix code, next symbol) into one int: faster than tuple keys.
        key = (prefix << 8) | symbol
        code = table.get(key)
        if code is not None:
            prefix = code
            continue
        emit(prefix)
        if next_code < 4096:
            table[key] = next_code
            next_code += 1
            # A decoder widens one code later than the encoder adds it, so widen when the
            # code just added no longer fits the current width.
            if next_code - 1 == (1 << width) and width < 12:
                width += 1
        else:
            emit(clear)
            table.clear()
            next_code = end + 1
            width = min_code_size + 1
        prefix = symbol
    emit(prefix)
    emit(end)
    if nbits:
        out.append(acc & 255)
    return bytes(out)


def _sub_blocks(data: bytes) -> bytes:
    out = bytearray()
    for i in range(0, len(data), 255):
        chunk = data[i:i + 255]
        out.append(len(chunk))
        out += chunk
    out.append(0)
    return bytes(out)


def _changed_box(prev: np.ndarray, frame: np.ndarray) -> tuple[int, int, int, int]:
    """``(top, left, height, width)`` of the pixels that differ (1x1 at the origin when none,
    since a frame must still be written to keep its delay)."""
    diff = np.any(prev != frame, axis=2)
    rows = np.flatnonzero(diff.any(axis=1))
    if len(rows) == 0:
        return 0, 0, 1, 1
    cols = np.flatnonzero(diff.any(axis=0))
    return int(rows[0]), int(cols[0]), int(rows[-1] - rows[0] + 1), int(cols[-1] - cols[0] + 1)


def _gif_frame(patch: np.ndarray, top: int, left: int, delay_cs: int) -> bytes:
    palette, indices = _palette_indices(patch)
    bits = max(1, int(len(palette) - 1).bit_length())  # table size 2^bits, 2..256
    table = np.zeros((1 << bits, 3), np.uint8)
    table[:len(palette)] = palette
    h, w = indices.shape
    # Graphics control: disposal 1 (leave in place) so the next frame only paints changes.
    gce = b"\x21\xf9\x04" + struct.pack("<BHBB", 1 << 2, delay_cs, 0, 0)
    descriptor = b"\x2c" + struct.pack("<HHHHB", left, top, w, h, 0x80 | (bits - 1))
    min_code_size = max(2, bits)
    data = lzw_encode(indices.tobytes(), min_code_size)
    return gce + descriptor + table.tobytes() + bytes([min_code_size]) + _sub_blocks(data)


def write_gif(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float = 8.0) -> int:
    """Write an animated GIF that loops forever (NETSCAPE2.0 extension), ``fps`` frames a
    second. Frames ([H, W, 3] uint8, all one size) are encoded as they come: each after the
    first stores only the rectangle that changed, with its own colour table. Returns the
    number of frames written."""
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    # Browsers stretch delays under 2 centiseconds to 10, so more than 50 fps is written as 50.
    delay_cs = max(2, round(100 / fps))
    count = 0
    prev: np.ndarray | None = None
    with open(path, "wb") as f:
        for frame in frames:
            frame = _check_rgb(frame)
            if prev is None:
                h, w, _ = frame.shape
                # No global colour table: every frame carries a local one.
                f.write(b"GIF89a" + struct.pack("<HHBBB", w, h, 0x70, 0, 0))
                f.write(b"\x21\xff\x0bNETSCAPE2.0\x03\x01" + struct.pack("<H", 0) + b"\x00")
                f.write(_gif_frame(frame, 0, 0, delay_cs))
            else:
                if frame.shape != prev.shape:
                    raise ValueError(f"frame {count} is {frame.shape[:2]}, the first was "
                                     f"{prev.shape[:2]}")
                top, left, h, w = _changed_box(prev, frame)
                f.write(_gif_frame(frame[top:top + h, left:left + w], top, left, delay_cs))
            prev = frame
            count += 1
        if prev is None:
            raise ValueError("a GIF needs at least one frame")
        f.write(b"\x3b")
    return count


# ----------------------------------------------------------------------------------------
# Whole games


def save_gif(states: Iterable[State], path: str | os.PathLike, fps: float = 8.0,
             cell_px: int = 16, view_of: int | None = None) -> int:
    """Render each state and write them as one animated GIF. Returns the frame count."""
    return write_gif(path, (render_rgb(s, cell_px, view_of) for s in states), fps)


def save_pngs(states: Iterable[State], directory: str | os.PathLike,
              cell_px: int = 16, view_of: int | None = None) -> list[str]:
    """Write ``step_0000.png``, ``step_0001.png``, ... (named by step count) into
    ``directory`` (created if missing). Returns the paths written."""
    os.makedirs(directory, exist_ok=True)
    paths = []
    for s in states:
        path = os.path.join(directory, f"step_{s.step_count:04d}.png")
        write_png(path, render_rgb(s, cell_px, view_of))
        paths.append(path)
    return paths


__all__ = ["animate_text", "encode_png", "lzw_encode", "render_rgb", "render_text",
           "save_gif", "save_pngs", "status_line", "write_gif", "write_png"]
