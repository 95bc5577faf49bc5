"""Text and RGB rendering, and our PNG and GIF encoders checked by decoding what they write
(PNG with zlib, GIF with the small LZW decoder below; with Pillow too when it is installed)."""
from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

import env
from env.ascii import text_to_board
from env.observe import observe
from env.replays.render import (AGENT_RGB, BOMB_FUSE_RGB, BOMB_RGB, FLAME_INNER_RGB, FOG_RGB,
                        PASSAGE_RGB, RIGID_RGB, WOOD_RGB, encode_png, lzw_encode, render_rgb,
                        render_text, save_gif, save_pngs, status_line, write_gif, write_png)
from env.state import AgentState, Bomb, Flame, State

# ----------------------------------------------------------------------------------------
# Decoders used only to check the encoders.


def decode_png(data: bytes) -> np.ndarray:
    """8-bit RGB, filter 0 only (what `encode_png` writes); checks every chunk's CRC."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, []
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, kind
        chunks.append((kind, body))
        pos += 12 + length
    assert [k for k, _ in chunks] == [b"IHDR", b"IDAT", b"IEND"]
    w, h, depth, colour, comp, filt, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    assert (depth, colour, comp, filt, interlace) == (8, 2, 0, 0, 0)
    raw = np.frombuffer(zlib.decompress(chunks[1][1]), np.uint8).reshape(h, 1 + 3 * w)
    assert not raw[:, 0].any()  # filter type 0 on every row
    return raw[:, 1:].reshape(h, w, 3)


def lzw_decode(data: bytes, min_code_size: int) -> list[int]:
    clear, end = 1 << min_code_size, (1 << min_code_size) + 1
    width, pos, out = min_code_size + 1, 0, []
    table: list[list[int]] = []
    prev: list[int] | None = None
    total_bits = len(data) * 8
    value = int.from_bytes(data, "little")
    while pos + width <= total_bits:
        code = (value >> pos) & ((1 << width) - 1)
        pos += width
        if code == clear:
            table = [[i] for i in range(clear)] + [[], []]
            width, prev = min_code_size + 1, None
            continue
        if code == end:
            return out
        if prev is None:
            entry = table[code]
        elif code < len(table):
            entry = table[code]
            if len(table) < 4096:
                table.append(prev + entry[:1])
        else:
            assert code == len(table), f"code {code} beyond table {len(table)}"
            entry = prev + prev[:1]
            table.append(entry)
        out.extend(entry)
        prev = entry
        if len(table) == (1 << width) and width < 12:
            width += 1
    raise AssertionError("LZW stream without an end code")


def decode_gif(data: bytes) -> tuple[list[np.ndarray], list[int], int | None]:
    """Frames (composited, as a viewer shows them), their delays (cs) and the loop count."""
    assert data[:6] == b"GIF89a"
    w, h, packed, _bg, _aspect = struct.unpack("<HHBBB", data[6:13])
    pos = 13
    global_table = None
    if packed & 0x80:
        size = 3 << ((packed & 7) + 1)
        global_table = np.frombuffer(data[pos:pos + size], np.uint8).reshape(-1, 3)
        pos += size
    canvas = np.zeros((h, w, 3), np.uint8)
    frames, delays, loop = [], [], None
    delay = 0
    while True:
        intro = data[pos]
        pos += 1
        if intro == 0x3B:
            return frames, delays, loop
        if intro == 0x21:
            label = data[pos]
            pos += 1
            blocks = []
            while data[pos]:
                blocks.append(data[pos + 1:pos + 1 + data[pos]])
                pos += 1 + data[pos]
            pos += 1
            if label == 0xF9:
                packed_gce, delay, _t = struct.unpack("<BHB", blocks[0])
                assert (packed_gce >> 2) & 7 in (0, 1)  # no disposal we would need to undo
            elif label == 0xFF and blocks[0] == b"NETSCAPE2.0":
                assert blocks[1][0] == 1
                (loop,) = struct.unpack("<H", blocks[1][1:3])
            continue
        assert intro == 0x2C, f"unexpected block 0x{intro:02x} at {pos - 1}"
        left, top, fw, fh, packed_img = struct.unpack("<HHHHB", data[pos:pos + 9])
        pos += 9
        assert not packed_img & 0x40, "interlaced"
        table = global_table
        if packed_img & 0x80:
            size = 3 << ((packed_img & 7) + 1)
            table = np.frombuffer(data[pos:pos + size], np.uint8).reshape(-1, 3)
            pos += size
        assert table is not None
        min_code_size = data[pos]
        pos += 1
        stream = bytearray()
        while data[pos]:
            stream += data[pos + 1:pos + 1 + data[pos]]
            pos += 1 + data[pos]
        pos += 1
        indices = np.array(lzw_decode(bytes(stream), min_code_size), np.int64)
        assert len(indices) == fw * fh
        assert top + fh <= h and left + fw <= w
        canvas[top:top + fh, left:left + fw] = table[indices].reshape(fh, fw, 3)
        frames.append(canvas.copy())
        delays.append(delay)


# ----------------------------------------------------------------------------------------
# A hand-built position with one of everything.

SHOWCASE = """
0 . b * . # . .
. + e * r # . .
. # k * . . . .
b . . + . 1 . .
. . b . 2 # . .
3 . + . . b . .
. . . . . . . .
. . . . . . . .
"""


def showcase() -> State:
    board, n = text_to_board(SHOWCASE)
    cfg = env.get_config("OneVsOne-v0")
    assert n == cfg.board_size
    # Four agents on a 2-agent config is fine for drawing: the renderer reads only the board.
    agents = (AgentState(0, 0, True, 1, 2, False), AgentState(1, 29, True, 2, 3, True),
              AgentState(2, 36, True, 1, 2, False), AgentState(3, 40, True, 0, 2, False))
    bombs = (Bomb(2, 9, 2, 0, 0), Bomb(24, 5, 2, 0, 0), Bomb(34, 1, 2, 0, 0),
             Bomb(45, 3, 2, 0, 1), Bomb(0, 7, 2, 0, 0))
    flames = (Flame(3, 2), Flame(11, 1), Flame(19, 2))
    return State(cfg, 3, board, agents, bombs, flames)


def test_render_text_is_the_ascii_board_and_a_status_line():
    s = showcase()
    lines = render_text(s).splitlines()
    assert lines[:8] == [row.replace(" ", "") for row in SHOWCASE.strip().splitlines()]
    assert lines[8] == status_line(s)
    assert lines[8] == ("step 3/800 | A0 ammo 1 blast 2 | A1 ammo 2 blast 3 kick | "
                        "A2 ammo 1 blast 2 | A3 ammo 0 blast 2")


def test_render_text_marks_the_dead_and_colour_only_adds_escapes():
    s = env.new_game("mini", 0)
    s = s.replace(agents=(s.agents[0], s.agents[1]._replace(alive=False)))
    assert render_text(s).splitlines()[-1].endswith("A1 dead")
    coloured = render_text(s, color=True)
    assert "\x1b[" in coloured
    import re
    assert re.sub(r"\x1b\[[0-9;]*m", "", coloured) == render_text(s)


def test_render_rgb_shape_and_tiles():
    s = showcase()
    px = 16
    img = render_rgb(s, px)
    assert img.shape == (8 * px, 8 * px, 3) and img.dtype == np.uint8

    def tile(r, c):
        return img[r * px:(r + 1) * px, c * px:(c + 1) * px]

    def centre(r, c):
        return tuple(int(v) for v in tile(r, c)[px // 2, px // 2])

    assert centre(0, 5) == RIGID_RGB
    colours, counts = np.unique(tile(1, 1).reshape(-1, 3), axis=0, return_counts=True)
    assert tuple(colours[counts.argmax()]) == WOOD_RGB
    assert tuple(tile(0, 1)[2, 2]) == PASSAGE_RGB
    assert centre(2, 3) == FLAME_INNER_RGB
    assert centre(5, 0) == AGENT_RGB[3] and centre(3, 5) == AGENT_RGB[1]
    # Every kind of cell draws differently, and the four agents differ from one another.
    kinds = [(0, 5), (1, 1), (0, 1), (0, 3), (1, 2), (1, 4), (2, 2), (0, 2),
             (0, 0), (3, 5), (4, 4), (5, 0)]
    drawn = {tile(r, c).tobytes() for r, c in kinds}
    assert len(drawn) == len(kinds)


def test_bomb_fill_grows_as_its_fuse_burns():
    s = showcase()
    px = 32
    img = render_rgb(s, px)

    def red_pixels(r, c):
        t = img[r * px:(r + 1) * px, c * px:(c + 1) * px].reshape(-1, 3)
        return int(np.all(t == BOMB_FUSE_RGB, axis=1).sum())

    def dark_pixels(r, c):
        t = img[r * px:(r + 1) * px, c * px:(c + 1) * px].reshape(-1, 3)
        return int(np.all(t == BOMB_RGB, axis=1).sum())

    # lives: (0,2) 9, (3,0) 5, (5,5) 3, (4,2) 1
    fills = [red_pixels(0, 2), red_pixels(3, 0), red_pixels(5, 5), red_pixels(4, 2)]
    assert fills == sorted(fills) and fills[0] < fills[-1] and len(set(fills)) == 4
    assert dark_pixels(0, 2) > dark_pixels(4, 2) > 0


def test_agent_on_its_bomb_shows_both():
    s = showcase()
    px = 32
    img = render_rgb(s, px)
    t = img[:px, :px].reshape(-1, 3)
    assert np.all(t == BOMB_RGB, axis=1).any() and np.all(t == AGENT_RGB[0], axis=1).any()


def test_render_rgb_of_real_games_for_every_config():
    for name in ("mini", "OneVsOne-v0", "ffa", "team"):
        s = env.new_game(name, 1)
        n = s.config.board_size
        img = render_rgb(s, 8)
        assert img.shape == (8 * n, 8 * n, 3)
    with pytest.raises(ValueError, match="cell_px"):
        render_rgb(s, 2)


def test_png_round_trip(tmp_path):
    img = render_rgb(showcase(), 12)
    path = tmp_path / "board.png"
    write_png(path, img)
    assert np.array_equal(decode_png(path.read_bytes()), img)
    odd = np.random.default_rng(0).integers(0, 256, size=(3, 5, 3), dtype=np.uint8)
    assert np.array_equal(decode_png(encode_png(odd)), odd)


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3), np.float32),
                                 np.zeros((0, 4, 3), np.uint8), np.zeros((4, 4, 4), np.uint8)])
def test_png_refuses_what_is_not_an_rgb_image(bad):
    with pytest.raises(ValueError):
        encode_png(bad)


@pytest.mark.parametrize("min_code_size", [2, 3, 8])
def test_lzw_round_trip_including_table_resets(min_code_size):
    rng = np.random.default_rng(min_code_size)
    k = 1 << min_code_size
    # Random symbols fill the 4096-entry table quickly (forcing clear codes); long runs
    # exercise the code-equals-next-entry case.
    data = bytes(rng.integers(0, k, size=30000, dtype=np.uint8)) + bytes([1]) * 5000
    assert lzw_decode(lzw_encode(data, min_code_size), min_code_size) == list(data)
    assert lzw_decode(lzw_encode(b"", min_code_size), min_code_size) == []
    assert lzw_decode(lzw_encode(b"\x01", min_code_size), min_code_size) == [1]


def test_gif_round_trip_of_a_game(tmp_path):
    s = env.new_game("mini", 2)
    rng = np.random.default_rng(0)
    states = [s]
    for _ in range(25):
        s = env.step(s, [int(a) for a in rng.integers(6, size=2)]).state
        states.append(s)
    states.append(s)  # an unchanged frame must still come through
    path = tmp_path / "game.gif"
    assert save_gif(states, path, fps=5, cell_px=8) == len(states)
    frames, delays, loop = decode_gif(path.read_bytes())
    assert loop == 0  # loops forever
    assert delays == [20] * len(states)
    assert len(frames) == len(states)
    for state, frame in zip(states, frames):
        assert np.array_equal(frame, render_rgb(state, 8))


def test_gif_with_more_than_256_colours_is_quantized(tmp_path):
    rng = np.random.default_rng(1)
    noisy = [rng.integers(0, 256, size=(20, 30, 3), dtype=np.uint8) for _ in range(2)]
    path = tmp_path / "noise.gif"
    write_gif(path, noisy, fps=10)
    frames, delays, _ = decode_gif(path.read_bytes())
    assert delays == [10, 10]
    for got, want in zip(frames, noisy):
        # 3-3-2 levels: red and green within 255/7/2 rounding, blue within 255/3.
        err = np.abs(got.astype(int) - want.astype(int)).max(axis=(0, 1))
        assert err[0] <= 37 and err[1] <= 37 and err[2] <= 85


def test_gif_refuses_bad_input(tmp_path):
    with pytest.raises(ValueError, match="at least one frame"):
        write_gif(tmp_path / "a.gif", [], fps=8)
    with pytest.raises(ValueError, match="fps"):
        write_gif(tmp_path / "b.gif", [np.zeros((2, 2, 3), np.uint8)], fps=0)
    with pytest.raises(ValueError, match="frame 1"):
        write_gif(tmp_path / "c.gif", [np.zeros((2, 2, 3), np.uint8),
                                       np.zeros((3, 2, 3), np.uint8)], fps=8)


def test_gif_and_png_open_in_pillow_when_installed(tmp_path):
    Image = pytest.importorskip("PIL.Image")
    states = [env.new_game("ffa", 0)]
    for _ in range(5):
        states.append(env.step(states[-1], [5, 1, 2, 3]).state)
    save_gif(states, tmp_path / "g.gif", fps=8, cell_px=8)
    with Image.open(tmp_path / "g.gif") as im:
        for i, state in enumerate(states):
            im.seek(i)
            assert np.array_equal(np.asarray(im.convert("RGB")), render_rgb(state, 8))
    write_png(tmp_path / "p.png", render_rgb(states[-1], 8))
    with Image.open(tmp_path / "p.png") as im:
        assert np.array_equal(np.asarray(im.convert("RGB")), render_rgb(states[-1], 8))


def test_save_pngs_names_frames_by_step(tmp_path):
    states = [env.new_game("mini", 0)]
    states.append(env.step(states[0], [0, 0]).state)
    paths = save_pngs(states, tmp_path / "frames", cell_px=4)
    assert [p.rsplit("/", 1)[-1] for p in paths] == ["step_0000.png", "step_0001.png"]
    assert np.array_equal(decode_png(open(paths[1], "rb").read()), render_rgb(states[1], 4))


def test_a_rolling_bomb_shows_its_direction():
    s = showcase()
    px = 16
    still = render_rgb(s, px)
    tiles = []
    for direction in range(5):
        bombs = tuple(b._replace(moving_direction=direction) if b.position == 24 else b
                      for b in s.bombs)
        img = render_rgb(s.replace(bombs=bombs), px)
        tiles.append(img[3 * px:4 * px, :px].tobytes())
        # Only the rolling bomb's own tile changes.
        outside = np.ones(img.shape[:2], bool)
        outside[3 * px:4 * px, :px] = False
        assert np.array_equal(img[outside], still[outside])
    assert len(set(tiles)) == 5


def test_view_of_draws_the_fog_of_the_agents_observation():
    s = env.new_game("team", 0)
    n = s.config.board_size
    fogged = observe(s, 0)["board"] == env.Item.Fog
    assert fogged.any() and not fogged.all()
    text = render_text(s, view_of=0).splitlines()[:n]
    assert [[ch == "?" for ch in row] for row in text] == fogged.tolist()
    px = 8
    img = render_rgb(s, px, view_of=0)
    full = render_rgb(s, px)
    fog_tiles = set()
    for r in range(n):
        for c in range(n):
            t = img[r * px:(r + 1) * px, c * px:(c + 1) * px]
            if fogged[r, c]:
                fog_tiles.add(t.tobytes())
            else:
                assert np.array_equal(t, full[r * px:(r + 1) * px, c * px:(c + 1) * px])
    assert len(fog_tiles) == 1
    fog = np.frombuffer(fog_tiles.pop(), np.uint8).reshape(-1, 3)
    assert np.all(fog == FOG_RGB, axis=1).mean() > 0.5
    # Full view: nothing to hide, and a wrong agent id is refused.
    ffa = env.new_game("ffa", 0)
    assert np.array_equal(render_rgb(ffa, px, view_of=1), render_rgb(ffa, px))
    with pytest.raises(ValueError, match="view_of"):
        render_text(s, view_of=7)
