"""A web page that plays a replay: ``pi-a3c view REPLAY.json [--out page.html | --serve PORT]``.

The page is one self-contained HTML file (its script, styles and the game itself inside; it
fetches nothing and links nowhere), built from the template ``viewer.html`` beside this
module and the replayed states:

* the board with walls, wood, power-ups, flames (their life), bombs (their timer, an arrow
  when rolling, a badge under the agent that stands on one) and the agents;
* per agent: its team in team games (the title shows the teams too), alive or dead (and
  when), ammo, blast strength, kick, position, the action it
  takes from this step;
* the result, every death (suicides marked), and whether every recorded digest matched
  when the replay was re-run here (a divergent replay is shown up to where it diverged);
* the planner's visit counts per action at each step, when the replay carries them
  (``pi-a3c record --agents mcts:...`` keeps them in ``metadata.visits``);
* play/pause, step back and forth, first/last, speed, a timeline slider; keys: space
  plays or pauses, the arrow keys step. ``#step=N`` in the address opens step N
  (``#step=N&play`` starts playing, ``&speed=X`` sets the speed), and the address follows
  the shown step, so a link points at a moment of the game.

Colours are the ones `env.replays.render` draws GIFs with, so a frame of the page and a frame of
``pi-a3c replay --gif`` look alike.
"""
from __future__ import annotations

import errno
import http.server
import json
import os
import socketserver
from importlib import resources
from typing import Any, Callable

from . import render
from ..config import GameConfig
from ..constants import ACTION_NAMES, AGENT0, BOMB, EXTRA_BOMB, FLAMES, FOG, INCR_RANGE, \
    KICK, PASSAGE, RIGID, WOOD, GameType
from .replay import Replay, check, describe_result
from ..state import State

TEMPLATE = "viewer.html"
_DATA_MARK = "__REPLAY_DATA__"
_CODE_CHARS = "0123456789abcd"  # board code -> one character (codes 0..13)


def palette() -> dict[str, Any]:
    """The page's colours, as ``#rrggbb``, taken from `env.replays.render`."""
    hexa = lambda rgb: "#%02x%02x%02x" % tuple(rgb)  # noqa: E731
    return {
        "codes": {str(PASSAGE): hexa(render.PASSAGE_RGB), str(RIGID): hexa(render.RIGID_RGB),
                  str(WOOD): hexa(render.WOOD_RGB), str(BOMB): hexa(render.BOMB_RGB),
                  str(FLAMES): hexa(render.FLAME_OUTER_RGB), str(FOG): hexa(render.FOG_RGB),
                  str(EXTRA_BOMB): hexa(render.EXTRA_BOMB_RGB),
                  str(INCR_RANGE): hexa(render.INCR_RANGE_RGB), str(KICK): hexa(render.KICK_RGB),
                  **{str(AGENT0 + i): hexa(rgb) for i, rgb in enumerate(render.AGENT_RGB)}},
        "flame_old": hexa(render.FLAME_OLD_RGB),
        "grid": hexa(render.GRID_RGB),
        "fuse": hexa(render.BOMB_FUSE_RGB),
    }


def frame_data(state: State) -> dict[str, Any]:
    """One state as the page reads it (flat cell indices, row-major)."""
    return {
        "step": state.step_count,
        "board": "".join(_CODE_CHARS[c] for c in state.board),
        "bombs": [[b.position, b.life, b.blast_strength, b.moving_direction, b.owner]
                  for b in state.bombs],
        "flames": [[f.position, f.life] for f in state.flames],
        "agents": [[a.position, int(a.alive), a.ammo, a.blast_strength, int(a.can_kick)]
                   for a in state.agents],
    }


def _counts(value: Any) -> list[int] | None:
    # Metadata is free-form: show only what is a list of six non-negative integers.
    if (isinstance(value, list) and len(value) == len(ACTION_NAMES)
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value)):
        return list(value)
    return None


def _visits(rep: Replay, frames: int) -> list[Any] | None:
    """``metadata.visits[step][slot]`` per frame (None where absent or malformed)."""
    visits = rep.metadata.get("visits")
    if not isinstance(visits, list):
        return None
    out = []
    for t in range(frames):
        joint = visits[t] if t < len(visits) else None
        out.append([_counts(c) for c in joint] if isinstance(joint, list) else None)
    return out


def team_numbers(cfg: GameConfig) -> list[int] | None:
    """Each agent's team (1, 2) in a team game, None in games without teams."""
    if cfg.game_type != GameType.Team:
        return None
    return [next(k + 1 for k, team in enumerate(cfg.teams) if i in team)
            for i in range(cfg.num_agents)]


def default_title(cfg: GameConfig, specs: list[str]) -> str:
    """``"mini: a vs b"``; a team game shows its teams: ``"team: a + c vs b + d"``."""
    if cfg.game_type != GameType.Team:
        return f"{cfg.name}: {' vs '.join(specs)}"
    return f"{cfg.name}: " + " vs ".join(" + ".join(specs[i] for i in team)
                                         for team in cfg.teams)


def viewer_data(rep: Replay, title: str | None = None) -> dict[str, Any]:
    """Everything the page shows, from a replay (re-run here, digests checked)."""
    result = check(rep)
    states = result.states
    first = states[0]
    cfg = first.config
    visits = _visits(rep, len(states))
    frames = []
    for t, state in enumerate(states):
        frame = frame_data(state)
        frame["actions"] = list(rep.actions[t]) if t < len(rep.actions) else None
        frame["visits"] = visits[t] if visits is not None else None
        frames.append(frame)
    agents = rep.metadata.get("agents")
    if not (isinstance(agents, list) and len(agents) == len(first.agents)):
        agents = [f"agent {i}" for i in range(len(first.agents))]
    deaths = {}
    for agent_id, death in rep.result.get("deaths", {}).items():
        by = [int(o) for o in death.get("by", [])]
        # A suicide by the paper's count: its own flames, old or new (version 1 files
        # know only this step's blasts).
        burned = [int(o) for o in death.get("burned_by", by)]
        deaths[str(agent_id)] = {"step": int(death["step"]), "by": by,
                                 "suicide": int(agent_id) in burned}
    team_of = team_numbers(cfg)
    return {
        "title": title or default_title(cfg, [str(a) for a in agents]),
        "team_of": team_of,
        "config": cfg.name,
        "n": cfg.board_size,
        "max_steps": cfg.max_steps,
        "agent_specs": [str(a) for a in agents],
        "action_names": list(ACTION_NAMES),
        "palette": palette(),
        "frames": frames,
        "summary": describe_result(rep),
        "result": rep.result,
        "deaths": deaths,
        "seed": rep.metadata.get("seed"),
        "check": (f"all {result.total} digests matched" if result.ok else
                  f"{result.matched} of {result.total} digests matched; {result.error}"),
        "check_ok": result.ok,
    }


def _json_for_html(data: dict[str, Any]) -> str:
    # Inside <script> the text must not close the element or open a comment: escape the
    # characters that could (JSON reads the escapes back as the same characters).
    text = json.dumps(data, separators=(",", ":"), sort_keys=True)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def render_page(data: dict[str, Any]) -> str:
    """The HTML page for `viewer_data`."""
    template = resources.files(__package__).joinpath(TEMPLATE).read_text(encoding="utf-8")
    if template.count(_DATA_MARK) != 1:
        raise RuntimeError(f"{TEMPLATE} must hold the data mark exactly once")
    return template.replace(_DATA_MARK, _json_for_html(data))


def page_for_replay(rep: Replay, title: str | None = None) -> str:
    return render_page(viewer_data(rep, title))


def write_page(rep: Replay, path: str | os.PathLike, title: str | None = None) -> int:
    """Write the page to ``path``; returns its size in bytes."""
    page = page_for_replay(rep, title).encode("utf-8")
    with open(path, "wb") as f:
        f.write(page)
    return len(page)


class _PageServer(socketserver.ThreadingMixIn, http.server.HTTPServer):
    daemon_threads = True
    allow_reuse_address = True


def serve_page(page: str, port: int, host: str = "127.0.0.1",
               ready: Callable[[str], None] | None = None) -> None:
    """Serve ``page`` at ``http://host:port/`` until interrupted (Ctrl-C). ``port`` 0 picks a
    free port; ``ready(url)`` is called once the socket listens."""
    body = page.encode("utf-8")

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (the stdlib's name)
            if self.path.split("?")[0] not in ("/", "/index.html"):
                self.send_error(404, "only / is served")
                return
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, format: str, *args: Any) -> None:  # quiet: one line per view
            pass

    try:
        server = _PageServer((host, port), Handler)
    except OSError as e:  # the bare "Address already in use" names no address
        cause = "the port is in use" if e.errno == errno.EADDRINUSE else e.strerror or str(e)
        raise OSError(e.errno, f"cannot serve the page at http://{host}:{port}/: {cause}"
                      ) from None
    with server:
        url = f"http://{host}:{server.server_address[1]}/"
        if ready is not None:
            ready(url)
        try:
            server.serve_forever(poll_interval=0.25)
        except KeyboardInterrupt:
            pass


__all__ = ["default_title", "frame_data", "page_for_replay", "palette", "render_page",
           "serve_page", "team_numbers", "viewer_data", "write_page"]
