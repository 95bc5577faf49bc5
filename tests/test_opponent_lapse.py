"""An opponent between Static and Rule-based (`TrainConfig.opponent_lapse`): its moves lapse
to Stop with a chance that may fall over the run. Real games on the kernel and the reference,
a real worker and its real network."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from workers.config import TrainConfig, opponent_lapse_at
from parameter_server.protocol import PushReply, WeightsReply
from workers.model import get_weights
from workers.rollout import BatchCollector, KernelMatch, Match
from workers.seeding import GAMES, child
from workers.worker import Worker

from tests.test_many_games import _same_segment
from benchmarks.single_game import collect

torch.set_num_threads(1)
NOWHERE = "tcp://127.0.0.1:9"  # nothing here talks to the server


def _play(matches, steps: int, seed: int = 0) -> list[list]:
    """Step every match ``steps`` times with random learner actions; the states seen."""
    rng = np.random.default_rng(seed)
    seen = []
    for _ in range(steps):
        action = int(rng.integers(6))
        for m in matches:
            m.advance(action)
        seen.append([m.state for m in matches])
    return seen


def test_a_rule_based_opponent_that_always_lapses_plays_the_static_games():
    # Same board and seat streams, same learner actions: with every move lapsing, the
    # rule-based opponent's games are the Static opponent's, state for state.
    seeds = np.random.SeedSequence(11)
    lapsing = KernelMatch("mini", "rule-based", child(seeds, GAMES, 0))
    lapsing.lapse = 1.0
    static = KernelMatch("mini", "static", child(seeds, GAMES, 0))
    for states in _play([lapsing, static], 600):
        assert states[0] == states[1]
    assert lapsing.episodes == static.episodes > 0


def test_without_lapses_the_rule_based_opponent_moves_and_bombs():
    # The control of the test above: the same streams, lapse 0, and the games part at once.
    seeds = np.random.SeedSequence(11)
    plain = KernelMatch("mini", "rule-based", child(seeds, GAMES, 0))
    static = KernelMatch("mini", "static", child(seeds, GAMES, 0))
    assert any(a != b for a, b in _play([plain, static], 60))


@pytest.mark.parametrize("game", ["mini", "team"])
def test_lapsing_kernel_games_are_the_lapsing_reference_games(game):
    # Team games too, whose dead learner's games are played out with lapses (`_play_out`).
    seeds = np.random.SeedSequence(5)
    fast = [KernelMatch(game, "rule-based", child(seeds, GAMES, g)) for g in range(2)]
    slow = [Match(game, "rule-based", child(seeds, GAMES, g)) for g in range(2)]
    for m in fast + slow:
        m.lapse = 0.5
    collector = BatchCollector(fast, t_max=8)
    rng = np.random.default_rng(0)
    for _ in range(12):
        segments = collector.collect(lambda x, games: rng.integers(6, size=len(games)))
        for twin, seg in zip(slow, segments):
            queue = seg.actions.tolist()
            _same_segment(seg, collect(twin, lambda f, s, a: queue.pop(0), 8))
        assert [m.state for m in fast] == [m.state for m in slow]


@pytest.mark.parametrize("lapse", [0.25, 0.75])
def test_each_opponent_move_lapses_with_the_chance_and_the_learners_never(lapse):
    match = Match("mini", "static", 3)
    match.lapse = lapse
    n, kept = 4000, 0
    for _ in range(n):
        actions = [5, 5]
        match._lapse(actions)
        assert actions[match.learner] == 5
        kept += actions[1 - match.learner] == 5
    assert abs((n - kept) / n - lapse) < 0.03


def test_a_team_games_teammate_never_lapses_and_both_opponents_do():
    match = Match("team", "rule-based", 3)
    match.lapse = 1.0
    for _ in range(20):
        actions = [5, 5, 5, 5]
        match._lapse(actions)
        ours = {match.learner, match.learner ^ 2}
        assert [a for i, a in enumerate(actions) if i in ours] == [5, 5]
        assert [a for i, a in enumerate(actions) if i not in ours] == [0, 0]
        match._new_episode()  # another seat


def test_the_lapse_falls_linearly_over_the_versions_then_stays_zero():
    cfg = TrainConfig(opponent="rule-based", opponent_lapse=0.8, opponent_lapse_updates=1000)
    assert [opponent_lapse_at(cfg, v) for v in (-1, 0, 250, 500, 1000, 5000)] == \
        pytest.approx([0.8, 0.8, 0.6, 0.4, 0.0, 0.0])
    assert opponent_lapse_at(TrainConfig(opponent="rule-based", opponent_lapse=0.3), 10**6) == 0.3
    assert opponent_lapse_at(TrainConfig(), 0) == 0.0


def test_the_lapse_falls_over_training_time_or_frames_whichever_is_further_along():
    timed = TrainConfig(opponent="rule-based", opponent_lapse=1.0, opponent_lapse_time_s=600)
    assert [opponent_lapse_at(timed, 10**6, s) for s in (0, 150, 600, 900)] == \
        pytest.approx([1.0, 0.75, 0.0, 0.0])  # the versions do not count without their horizon
    both = timed.replace(opponent_lapse_frames=1000, opponent_lapse_updates=400)
    assert opponent_lapse_at(both, 100, 60.0, 500) == pytest.approx(0.5)  # frames lead
    assert opponent_lapse_at(both, 300, 60.0, 500) == pytest.approx(0.25)  # versions lead
    assert opponent_lapse_at(both, 0, 540.0, 0) == pytest.approx(0.1)  # time leads


@pytest.mark.parametrize("changes, message", [
    ({"opponent_lapse": 1.5}, "opponent_lapse must be in"),
    ({"opponent_lapse": -0.1}, "opponent_lapse must be in"),
    ({"opponent_lapse_updates": 100}, "opponent_lapse_updates schedules .* set it above 0"),
    ({"opponent_lapse_time_s": 60}, "opponent_lapse_time_s schedules .* set it above 0"),
    ({"opponent_lapse_frames": 10**5}, "opponent_lapse_frames schedules .* set it above 0"),
    ({"opponent_lapse": 0.5, "opponent_lapse_time_s": -1, "opponent": "rule-based"},
     "must be positive"),
    ({"opponent_lapse": 0.5, "opponent_lapse_updates": 0, "opponent": "rule-based"},
     "must be positive"),
    ({"opponent_lapse": 0.5, "opponent": "static"}, "a static opponent only stops"),
])
def test_bad_lapse_settings_are_refused_by_name(changes, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**changes)


def test_a_worker_sets_its_games_lapse_from_the_version_of_its_weights():
    cfg = TrainConfig(opponent="rule-based", opponent_lapse=1.0, opponent_lapse_updates=400,
                      envs_per_worker=3, t_max=8)
    worker = Worker(cfg, "a3c", "a", NOWHERE, seed=2)
    assert [m.lapse for m in worker.matches] == [1.0] * 3  # before the first weights
    weights = get_weights(worker.model)
    worker._load(WeightsReply(100, weights))
    assert [m.lapse for m in worker.matches] == [0.75] * 3
    worker._load(PushReply(True, None, 400, weights))
    assert [m.lapse for m in worker.matches] == [0.0] * 3
    worker.close()
    timed = Worker(cfg.replace(opponent_lapse_updates=None, opponent_lapse_frames=1000), "a3c",
                   "b", NOWHERE, seed=2)
    timed._load(WeightsReply(5, weights, trained_s=30.0, trained_frames=250))
    assert [m.lapse for m in timed.matches] == [0.75] * 3
    timed.close()


def test_each_episode_report_carries_the_lapse_its_game_ended_with():
    matches = [KernelMatch("mini", "rule-based", child(np.random.SeedSequence(3), GAMES, g))
               for g in range(2)]
    for m, lapse in zip(matches, (0.0, 0.4)):
        m.lapse = lapse
    reports = {0: [], 1: []}
    rng = np.random.default_rng(0)
    while not (reports[0] and reports[1]):
        for g, m in enumerate(matches):
            _, report = m.advance(int(rng.integers(6)))
            if report is not None:
                reports[g].append(report)
    assert {r["lapse"] for r in reports[0]} == {0.0} and {r["lapse"] for r in reports[1]} == {0.4}


def test_a_worker_against_an_opponent_that_always_lapses_never_meets_a_bomb_but_its_own():
    # A real worker's games: every bomb on the board is the learner's.
    cfg = TrainConfig(opponent="rule-based", opponent_lapse=1.0, envs_per_worker=4, t_max=20)
    worker = Worker(cfg, "a3c", "a", NOWHERE, seed=4)
    bombs = 0
    for _ in range(8):
        worker.play_and_learn()
        for m in worker.matches:
            for bomb in m.state.bombs:
                assert bomb.owner == m.learner
                bombs += 1
    assert bombs > 0
    worker.close()


def test_a_worker_of_a_real_server_lapses_by_the_versions_it_is_served(tmp_path):
    # Over loopback: the worker registers, pushes, and its games' lapse follows the
    # version the server hands back after each push.
    from tests.test_worker_server import ServerThread

    srv = ServerThread("tcp://127.0.0.1:*", tmp_path)
    try:
        cfg = TrainConfig(opponent="rule-based", opponent_lapse=1.0, opponent_lapse_updates=4,
                          envs_per_worker=2, t_max=8, timeout_s=3.0, heartbeat_s=0.5)
        worker = Worker(cfg, "a3c", "a-lapse", srv.endpoint, seed=1)
        summary = worker.run(max_updates=2, give_up_after_s=10)
        assert summary.updates == 2 and worker.version == srv.server.version == 2
        assert [m.lapse for m in worker.matches] == [0.5, 0.5]
        worker.run(max_updates=4, give_up_after_s=10)  # counts on from the 2 above
        assert worker.version >= 4 and [m.lapse for m in worker.matches] == [0.0, 0.0]
        worker.close()
    finally:
        srv.stop()


def test_a_worker_of_a_real_server_lapses_by_the_frames_the_server_counted(tmp_path):
    # The server's weights replies carry its frame count and training time: after the
    # pushes, the worker's lapse is the one for the frames the server had counted.
    from tests.test_worker_server import ServerThread

    srv = ServerThread("tcp://127.0.0.1:*", tmp_path)
    try:
        cfg = TrainConfig(opponent="rule-based", opponent_lapse=1.0, opponent_lapse_frames=64,
                          opponent_lapse_time_s=10**6, envs_per_worker=2, t_max=8, timeout_s=3.0,
                          heartbeat_s=0.5)
        worker = Worker(cfg, "a3c", "a-frames", srv.endpoint, seed=1)
        summary = worker.run(max_updates=2, give_up_after_s=10)
        frames = srv.server.stats.frames
        assert summary.updates == 2 and 0 < frames < 64
        assert [m.lapse for m in worker.matches] == pytest.approx([1 - frames / 64] * 2)
        worker.close()
    finally:
        srv.stop()
