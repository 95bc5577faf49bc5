"""One character per cell: the text form used by the terminal renderer and by the tests'
ASCII-art boards.

Legend: ``.`` passage, ``#`` rigid, ``+`` wood, ``b`` bomb, ``*`` flames, ``?`` fog,
``e`` extra-bomb, ``r`` incr-range, ``k`` kick, ``0``-``3`` agents (an agent on a bomb shows
the agent, as the board does)."""
from __future__ import annotations

from .constants import AGENT0, BOMB, EXTRA_BOMB, FLAMES, FOG, INCR_RANGE, KICK, PASSAGE, RIGID, \
    WOOD

CODE_TO_CHAR = {PASSAGE: ".", RIGID: "#", WOOD: "+", BOMB: "b", FLAMES: "*", FOG: "?",
                EXTRA_BOMB: "e", INCR_RANGE: "r", KICK: "k", 9: "d",
                AGENT0: "0", AGENT0 + 1: "1", AGENT0 + 2: "2", AGENT0 + 3: "3"}
CHAR_TO_CODE = {ch: code for code, ch in CODE_TO_CHAR.items()}


def board_to_text(board: bytes | bytearray, n: int) -> str:
    """Rows of characters, top row first."""
    return "\n".join("".join(CODE_TO_CHAR[board[r * n + c]] for c in range(n)) for r in range(n))


def text_to_board(text: str) -> tuple[bytes, int]:
    """Parse an ASCII-art board (blank lines and surrounding spaces ignored; spaces inside a
    row are ignored too, so rows may be written ``". # + 0"``). Returns ``(board, n)``."""
    rows = [line.replace(" ", "") for line in text.strip().splitlines() if line.strip()]
    n = len(rows)
    if any(len(row) != n for row in rows):
        raise ValueError(f"ASCII board must be square; got row lengths {[len(r) for r in rows]}")
    try:
        return bytes(CHAR_TO_CODE[ch] for row in rows for ch in row), n
    except KeyError as e:
        raise ValueError(f"unknown board character {e.args[0]!r}") from None
