"""The web replay viewer (``pi-a3c view``): the page's data against the replayed states, a
self-contained page, the CLI (--out, --serve), and the page itself in headless Chromium:
its DOM and screenshots at chosen steps against the replay's states, and its controls."""
from __future__ import annotations

import json
import re
import select
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import planner_service  # noqa: F401  (registers mcts)
from chromium import Chromium, find_chromium
from cli import main
from env.replays import render
from env.constants import AGENT0, BOMB, FLAMES, NEW_FLAME_LIFE
from env.replays.replay import Replay, record_game, replay
from env.replays.viewer import page_for_replay, palette, viewer_data


@pytest.fixture(scope="module")
def game() -> Replay:
    # The planner against the rule-based agent on mini: bombs, flames, wood burning and
    # visit counts for slot 0 at every step it acted; a tie at the 60-step limit (seed 2
    # since the rule-based agent's random stream changed, issue 19: seed 1 now ends early).
    return record_game("mini", ["mcts:20", "rule-based"], seed=2, max_steps=60, visits=True)


@pytest.fixture(scope="module")
def states(game):
    return list(replay(game))


def _chosen_steps(states) -> list[int]:
    """Three steps that show different things: a bomb ticking, flames, and the end."""
    with_bomb = next(t for t, s in enumerate(states) if s.bombs and not s.flames)
    with_flames = next(t for t, s in enumerate(states) if s.flames)
    return [with_bomb, with_flames, len(states) - 1]


def test_the_data_is_the_replayed_game(game, states):
    data = viewer_data(game)
    assert len(data["frames"]) == len(states) == len(game.actions) + 1
    for t, (frame, state) in enumerate(zip(data["frames"], states)):
        assert frame["step"] == state.step_count == t
        assert bytes(int(ch, 16) for ch in frame["board"]) == state.board
        assert frame["agents"] == [[a.position, int(a.alive), a.ammo, a.blast_strength,
                                    int(a.can_kick)] for a in state.agents]
        assert frame["bombs"] == [[b.position, b.life, b.blast_strength, b.moving_direction,
                                   b.owner] for b in state.bombs]
        assert frame["actions"] == (list(game.actions[t]) if t < len(game.actions) else None)
        if t < len(game.actions):
            assert frame["visits"][0] == game.metadata["visits"][t][0]
            assert sum(frame["visits"][0]) == 20 and frame["visits"][1] is None
    assert data["check_ok"] and data["check"] == f"all {len(game.actions)} digests matched"
    assert data["agent_specs"] == ["mcts:20", "rule-based"]


def test_the_page_is_self_contained_and_escapes_its_data(game):
    evil = Replay(game.config, game.initial_state, game.actions, game.digests, game.result,
                  {**game.metadata, "agents": ["</script><script>alert(1)</script>", "x"]})
    page = page_for_replay(evil)
    assert page.count("</script>") == 2  # the data block's and the program's own
    assert "alert(1)</script>" not in page
    for outside in ("http://", "https://", "src=", "href=", "@import", "url(", "fetch(",
                    "XMLHttpRequest", "WebSocket"):
        assert outside not in page, outside
    blob = re.search(r'<script id="replay-data" type="application/json">(.*?)</script>',
                     page, re.S).group(1)
    assert json.loads(blob)["agent_specs"][0] == "</script><script>alert(1)</script>"


def test_a_divergent_replay_is_shown_up_to_the_divergence(game):
    digests = list(game.digests)
    digests[5] = "0" * 16
    bad = Replay(game.config, game.initial_state, game.actions, tuple(digests), game.result,
                 game.metadata)
    data = viewer_data(bad)
    assert not data["check_ok"] and "5 of 60 digests matched" in data["check"]
    assert len(data["frames"]) == 6


def test_malformed_visit_counts_are_left_out(game):
    junk = [[["a"] * 6, [1, 2]], "x", [[1, 2, 3, 4, 5, 6], None]]
    odd = Replay(game.config, game.initial_state, game.actions, game.digests, game.result,
                 {**game.metadata, "visits": junk})
    frames = viewer_data(odd)["frames"]
    assert [f["visits"] for f in frames[:4]] == [[None, None], None,
                                                  [[1, 2, 3, 4, 5, 6], None], None]


def test_view_writes_a_page(tmp_path, game):
    path = tmp_path / "game.json"
    game.save(path)
    result = CliRunner().invoke(main, ["view", str(path)])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "game.html").read_text() == page_for_replay(game)
    assert "61 frames" in result.output
    out = tmp_path / "elsewhere.html"
    assert CliRunner().invoke(main, ["view", str(path), "--out", str(out)]).exit_code == 0
    assert out.exists()
    both = CliRunner().invoke(main, ["view", str(path), "--out", str(out), "--serve", "0"])
    assert both.exit_code != 0 and "not both" in both.output
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    bad = CliRunner().invoke(main, ["view", str(tmp_path / "bad.json")])
    assert bad.exit_code != 0 and "not a replay" in bad.output


def test_record_keeps_visit_counts_only_for_planners(tmp_path):
    out = tmp_path / "r.json"
    assert CliRunner().invoke(main, ["record", "--agents", "mcts:10,static", "--max-steps",
                                     "5", "--out", str(out)]).exit_code == 0
    visits = json.loads(out.read_text())["metadata"]["visits"]
    assert len(visits) == 5 and all(sum(v[0]) == 10 and v[1] is None for v in visits)
    assert CliRunner().invoke(main, ["record", "--agents", "mcts:10,static", "--max-steps",
                                     "5", "--no-visits", "--out", str(out)]).exit_code == 0
    assert "visits" not in json.loads(out.read_text())["metadata"]
    assert CliRunner().invoke(main, ["record", "--agents", "random,static", "--max-steps",
                                     "5", "--out", str(out)]).exit_code == 0
    assert "visits" not in json.loads(out.read_text())["metadata"]


def test_view_serves_the_page_on_loopback(tmp_path, game):
    path = tmp_path / "game.json"
    game.save(path)
    exe = Path(sys.executable).with_name("pi-a3c")
    proc = subprocess.Popen([str(exe), "view", str(path), "--serve", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url, deadline = None, time.monotonic() + 60
        while url is None:  # "serving ... at http://127.0.0.1:PORT/ (Ctrl-C stops)"
            left = max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([proc.stderr], [], [], left)
            line = proc.stderr.readline() if ready else ""
            if not line:
                raise AssertionError(f"no address from pi-a3c view (exit {proc.poll()})")
            found = re.search(r"http://127\.0\.0\.1:\d+/", line)
            url = found.group(0) if found else None
        with urllib.request.urlopen(url, timeout=10) as response:
            assert response.headers["Content-Type"].startswith("text/html")
            assert response.read().decode() == page_for_replay(game)
        with pytest.raises(urllib.error.HTTPError) as missing:
            urllib.request.urlopen(url + "other.js", timeout=10)
        assert missing.value.code == 404
    finally:
        proc.terminate()
        proc.wait(timeout=10)


# -- in a browser -------------------------------------------------------------------------

CHROMIUM = find_chromium()
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed")


def _hex_rgb(text: str) -> np.ndarray:
    return np.array([int(text[i:i + 2], 16) for i in (1, 3, 5)])


def _expected_colour(state, cell: int) -> np.ndarray:
    codes = palette()["codes"]
    code = state.board[cell]
    if code == FLAMES:
        life = max(f.life for f in state.flames if f.position == cell)
        return _hex_rgb(codes[str(FLAMES)] if life >= NEW_FLAME_LIFE else palette()["flame_old"])
    return _hex_rgb(codes[str(code)])


@pytest.fixture(scope="module")
def browser(tmp_path_factory, game):
    if CHROMIUM is None:
        pytest.skip("chromium is not installed")
    folder = tmp_path_factory.mktemp("viewer")
    page = folder / "game.html"
    page.write_text(page_for_replay(game))
    chrome = Chromium(CHROMIUM, str(folder / "profile"))
    try:
        chrome.open(page.as_uri() + "#step=0")
        yield chrome, page.as_uri()
    finally:
        chrome.close()


def _dom(chrome) -> dict:
    return chrome.evaluate("""(() => ({
      step: document.querySelector('#step-label').dataset.step,
      label: document.querySelector('#step-label').textContent,
      cells: Array.from(document.querySelectorAll('#board .cell')).map(c => {
        const r = c.getBoundingClientRect();
        return {code: +c.dataset.code, bomb: c.dataset.bombLife, flame: c.dataset.flameLife,
                text: c.textContent, x: r.left, y: r.top, w: r.width, h: r.height};
      }),
      agents: Array.from(document.querySelectorAll('#agents tbody tr')).map(r => ({
        alive: +r.dataset.alive, ammo: +r.dataset.ammo, blast: +r.dataset.blast,
        kick: +r.dataset.kick, text: r.textContent})),
      visits: Array.from(document.querySelectorAll('.visits')).map(v => ({
        agent: +v.dataset.agent, counts: v.dataset.visits.split(',').map(Number),
        chosen: (v.querySelector('.chosen .name') || {}).textContent})),
      result: document.querySelector('#result').textContent,
      playing: document.querySelector('#play').dataset.playing,
      slider: +document.querySelector('#slider').value,
    }))()""")


def _check_frame(chrome, state, game, t) -> np.ndarray:
    """The page shows ``state`` (step ``t``), in its DOM and on screen; returns the
    screenshot's colour of each cell."""
    dom = _dom(chrome)
    assert int(dom["step"]) == t == state.step_count and dom["slider"] == t
    assert [c["code"] for c in dom["cells"]] == list(state.board)
    bombs = {b.position: b.life for b in state.bombs}
    for cell, c in enumerate(dom["cells"]):
        code = state.board[cell]
        if code == BOMB or (code >= AGENT0 and cell in bombs):
            assert int(c["bomb"]) == bombs[cell] and str(bombs[cell]) in c["text"]
        else:
            assert c.get("bomb") is None
        if code == FLAMES:
            life = max(f.life for f in state.flames if f.position == cell)
            assert int(c["flame"]) == life + 1
        if code >= AGENT0:
            assert c["text"].startswith(str(code - AGENT0))
    for a, row in zip(state.agents, dom["agents"]):
        assert (row["alive"], row["ammo"], row["blast"], row["kick"]) == \
            (int(a.alive), a.ammo, a.blast_strength, int(a.can_kick))
    if t < len(game.actions):
        want = game.metadata["visits"][t][0]
        assert dom["visits"] == [{"agent": 0, "counts": want,
                                  "chosen": ["stop", "up", "down", "left", "right",
                                             "bomb"][game.actions[t][0]]}]
    else:
        assert dom["visits"] == [] and "game over" in dom["label"]
    shot = chrome.screenshot()
    colours = []
    for cell, c in enumerate(dom["cells"]):
        # A pixel near the cell's top-left corner: inside its background, clear of the
        # text in its middle and the bomb badge in its bottom-right corner.
        y, x = int(c["y"] + 4), int(c["x"] + 4)
        got = shot[y, x].astype(int)
        assert np.abs(got - _expected_colour(state, cell)).max() <= 3, (t, cell, got)
        colours.append(got)
    return np.array(colours)


@needs_chromium
def test_the_page_shows_the_replays_states_at_three_steps(browser, game, states):
    chrome, url = browser
    seen = {}
    for t in _chosen_steps(states):
        chrome.evaluate(f"location.hash = '#step={t}'")
        chrome.wait_for(f"document.querySelector('#step-label').dataset.step === '{t}'")
        seen[t] = _check_frame(chrome, states[t], game, t)
    a, b, c = seen.values()
    assert not np.array_equal(a, b) and not np.array_equal(b, c)  # the board changes
    assert "Tie after 60 steps" in _dom(chrome)["result"]
    # Nothing but the page itself was loaded.
    assert set(chrome.requested_urls()) <= {url + "#step=0", url}


@needs_chromium
def test_the_controls_step_play_and_pause(browser, game, states):
    chrome, _ = browser

    def click(button: str) -> None:
        chrome.evaluate(f"document.querySelector('#{button}').click()")

    t = _chosen_steps(states)[0]
    chrome.evaluate(f"location.hash = '#step={t}'")
    chrome.wait_for(f"document.querySelector('#step-label').dataset.step === '{t}'")
    click("next")
    _check_frame(chrome, states[t + 1], game, t + 1)
    click("prev")
    click("prev")
    _check_frame(chrome, states[t - 1], game, t - 1)
    click("last")
    _check_frame(chrome, states[-1], game, len(states) - 1)
    click("first")
    assert int(_dom(chrome)["step"]) == 0
    chrome.evaluate("(() => { const s = document.querySelector('#slider');"
                    f" s.value = '{t}'; s.dispatchEvent(new Event('input')); }})()")
    _check_frame(chrome, states[t], game, t)
    chrome.evaluate("(() => { const s = document.querySelector('#speed'); s.value = '8';"
                    " s.dispatchEvent(new Event('change')); })()")
    click("play")
    assert _dom(chrome)["playing"] == "1"
    chrome.wait_for(f"+document.querySelector('#step-label').dataset.step >= {t + 5}",
                    timeout_s=10)
    click("play")  # pause
    paused = _dom(chrome)
    assert paused["playing"] == "0"
    time.sleep(0.4)
    assert _dom(chrome)["step"] == paused["step"]
    step = int(paused["step"])
    _check_frame(chrome, states[step], game, step)


def test_team_games_show_their_teams(tmp_path):
    rep = record_game("team", ["rule-based", "static", "random", "static"], seed=2,
                      max_steps=8)
    data = viewer_data(rep)
    assert data["team_of"] == [1, 2, 1, 2]
    assert data["title"] == "team: rule-based + random vs static + static"
    solo = viewer_data(record_game("ffa", ["static"] * 4, seed=2, max_steps=3))
    assert solo["team_of"] is None and solo["title"] == "ffa: static vs static vs static vs static"
    page = page_for_replay(rep)
    assert "DATA.team_of" in page and "tr.dataset.team" in page


def test_view_of_a_divergent_replay_warns_and_fails(tmp_path, game):
    digests = list(game.digests)
    digests[5] = "0" * 16
    Replay(game.config, game.initial_state, game.actions, tuple(digests), game.result,
           game.metadata).save(tmp_path / "bad.json")
    result = CliRunner().invoke(main, ["view", str(tmp_path / "bad.json")])
    assert result.exit_code == 1
    assert "wrote" in result.output and "6 frames" in result.output
    assert "replay check failed: 5 of 60 digests matched" in result.output
    assert (tmp_path / "bad.html").exists()
    # The page does not call the divergence the end of the game.
    page = (tmp_path / "bad.html").read_text()
    assert "DATA.result.done && DATA.check_ok" in page


def test_serving_on_a_port_in_use_names_the_port():
    import socket

    from env.replays.viewer import serve_page

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(OSError, match=f"http://127.0.0.1:{port}/: the port is in use"):
            serve_page("<html></html>", port)


@needs_chromium
def test_the_page_shows_teams_and_does_not_call_a_divergence_game_over(tmp_path, game):
    team = record_game("team", ["rule-based", "static", "random", "static"], seed=2,
                       max_steps=8)
    digests = list(game.digests)
    digests[5] = "0" * 16
    bad = Replay(game.config, game.initial_state, game.actions, tuple(digests), game.result,
                 game.metadata)
    (tmp_path / "team.html").write_text(page_for_replay(team))
    (tmp_path / "bad.html").write_text(page_for_replay(bad))
    chrome = Chromium(CHROMIUM, str(tmp_path / "profile"))
    try:
        chrome.open((tmp_path / "team.html").as_uri() + "#step=8")
        seen = chrome.evaluate("""(() => ({
          title: document.querySelector('#title').textContent,
          teams: Array.from(document.querySelectorAll('#agents tbody tr')).map(
            r => [r.dataset.team, r.querySelector('.team').textContent]),
          label: document.querySelector('#step-label').textContent}))()""")
        assert seen["title"].startswith("team: rule-based + random vs static + static")
        assert seen["teams"] == [["1", " team 1"], ["2", " team 2"], ["1", " team 1"],
                                 ["2", " team 2"]]
        assert "game over" in seen["label"]  # a replay that checks out and ended
        chrome.open((tmp_path / "bad.html").as_uri() + "#step=5")
        label = chrome.evaluate("document.querySelector('#step-label').textContent")
        assert "game over" not in label and "diverges after this step" in label
        assert chrome.evaluate("document.querySelectorAll('#agents .team').length") == 0
    finally:
        chrome.close()
