"""The optional recent-cells plane (plane 28, `TrainConfig.recent_cells`): the history it
keeps, the same plane from the reference encoder and from the packed-state twin, and a
29-plane network through the worker, the server, evaluation and a ``policy:`` agent."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks.single_game import collect
from env import get_config, new_game, step
from env.constants import DOWN, LEFT, RIGHT, STOP, UP
from env.features import (NUM_PLANES, P_RECENT, RECENT_CELLS, FeatureEncoder, RecentCells,
                          plane_count)
from env.observe import observe
from tests.test_many_games import _same_segment
from tests.test_worker_server import FAST, ServerThread
from workers.config import TrainConfig
from workers.evaluate import evaluate_model
from workers.model import ActorCritic, get_weights, initial_weights, model_for_weights
from workers.policy_agent import PolicyAgent
from workers.rollout import BatchCollector, KernelMatch, Match
from workers.seeding import GAMES, child
from workers.worker import Worker


def _grid(plane: np.ndarray) -> list[str]:
    """A plane as rows of digits: the age of the visit a cell holds (1 = the last step), '.'
    where it holds none."""
    ages = np.rint(RECENT_CELLS + 1 - plane * RECENT_CELLS).astype(int)
    return ["".join("." if v == 0 else str(a) for v, a in zip(row_v, row_a))
            for row_v, row_a in zip(plane, ages)]


def test_the_plane_holds_the_last_six_cells_by_age_the_latest_visit_winning():
    recent = RecentCells()
    # A walk on a 4x4 board: right along row 0, down, back left onto (1, 0), then up onto
    # (0, 0) again. Each cell is seen twice at its step (a bootstrap state is encoded
    # again as the next segment's first): no change.
    walk = [0, 1, 2, 3, 7, 6, 5, 4, 0]
    for step_count, cell in enumerate(walk):
        recent.see(step_count, cell)
        recent.see(step_count, cell)
    plane = recent.paint(np.full((4, 4), 9.0, dtype=np.float32))
    # The current cell (0) is no part of its own history; cells 0 and 1 aged out.
    assert recent.history() == [4, 5, 6, 7, 3, 2]
    assert _grid(plane) == ["..65",
                            "1234",
                            "....",
                            "...."]
    # Standing still remembers the cell once a step; a later visit replaces an older one.
    recent.see(9, 0)
    recent.see(10, 4)
    assert recent.history() == [0, 0, 4, 5, 6, 7]
    assert _grid(recent.paint(np.zeros((4, 4), np.float32))) == ["1...",
                                                                 "3456",
                                                                 "....",
                                                                 "...."]


def test_a_dead_observer_and_a_new_game_leave_no_cells():
    recent = RecentCells()
    for step_count, cell in enumerate([5, 6, -1, -1]):
        recent.see(step_count, cell)
    assert recent.history() == [6, 5]  # the cells while alive, nothing once dead
    recent.see(1, 9)  # an earlier step: another game began without reset()
    assert recent.history() == []
    recent.see(2, 10)
    assert recent.history() == [9]
    plane = np.zeros((4, 4), np.float32)
    assert recent.paint(plane)[2, 1] == 1.0 and plane.sum() == 1.0


def test_the_encoder_adds_the_plane_and_keeps_the_28_others():
    config = get_config("mini")
    state = new_game(config, 4, "adjacent")
    me = 0
    plain, with_recent = FeatureEncoder(config, me), FeatureEncoder(config, me, recent_cells=True)
    moves = [RIGHT, LEFT, DOWN, UP, RIGHT, DOWN, STOP, LEFT, UP, RIGHT]
    cells: list[int] = []
    for t, move in enumerate(moves):
        obs = observe(state, me)
        a, b = plain.encode(obs), with_recent.encode(obs)
        assert a.shape == (NUM_PLANES, 8, 8) and b.shape == (plane_count(True), 8, 8)
        np.testing.assert_array_equal(a, b[:NUM_PLANES])
        expected = np.zeros((8, 8), np.float32)
        for age, cell in enumerate(reversed(cells[-RECENT_CELLS:]), 1):
            if expected[divmod(cell, 8)] == 0:
                expected[divmod(cell, 8)] = (RECENT_CELLS + 1 - age) / RECENT_CELLS
        np.testing.assert_array_equal(b[P_RECENT], expected)
        cells.append(state.agents[me].position)
        state = step(state, [move, STOP]).state
    assert len(set(cells)) > 2  # the walk went somewhere
    with pytest.raises(ValueError, match="no history"):
        with_recent.encode_state(state)


@pytest.mark.parametrize("game, opponent", [("mini", "rule-based"), ("ffa", "static")])
def test_kernel_games_give_the_reference_plane(game, opponent):
    # The packed-state twin feeds the same history from the packed state: the same
    # segments, plane 28 included, segment after segment and across episodes.
    seeds = np.random.SeedSequence(5)
    fast = [KernelMatch(game, opponent, child(seeds, GAMES, g), recent_cells=True)
            for g in range(2)]
    slow = [Match(game, opponent, child(seeds, GAMES, g), recent_cells=True) for g in range(2)]
    collector = BatchCollector(fast, t_max=8)
    rng = np.random.default_rng(1)
    episodes, lit = 0, 0
    for _ in range(12):
        segments = collector.collect(lambda x, games: rng.integers(6, size=len(games)))
        for twin, seg in zip(slow, segments):
            assert seg.features.shape[1] == plane_count(True)
            queue = seg.actions.tolist()
            _same_segment(seg, collect(twin, lambda f, s, a: queue.pop(0), 8))
            episodes += len(seg.episodes)
            lit += int((seg.features[:, P_RECENT] > 0).any())
    assert episodes > 0 and lit > 0


def test_a_collector_refuses_matches_of_different_planes():
    seeds = np.random.SeedSequence(5)
    with pytest.raises(ValueError, match="same planes"):
        BatchCollector([KernelMatch("mini", "static", child(seeds, GAMES, 0)),
                        KernelMatch("mini", "static", child(seeds, GAMES, 1),
                                    recent_cells=True)], t_max=4)


def test_a_29_plane_network_is_read_back_from_its_weights_and_plays():
    model = ActorCritic(8, planes=plane_count(True))
    assert model.conv[0].weight.shape[1] == 29
    again = model_for_weights(get_weights(model))
    assert again.planes == 29 and model_for_weights(initial_weights(8)).planes == NUM_PLANES
    with pytest.raises(ValueError, match="planes"):
        ActorCritic(8, planes=30)
    # Evaluation and a policy agent encode what the network reads.
    result = evaluate_model(again.eval(), "mini", "static", 3, "greedy", seed=2)
    assert result.games == 3
    agent = PolicyAgent(again.eval())
    agent.init_agent(1, get_config("mini"))
    state = new_game(get_config("mini"), seed=1)
    assert agent.encoder.recent is not None
    assert 0 <= agent.act(observe(state, 1)) < 6


def test_recent_cells_is_refused_with_a_planner_that_encodes_simulated_states():
    TrainConfig(recent_cells=True)
    with pytest.raises(ValueError, match="recent_cells"):
        TrainConfig(recent_cells=True, leaf_value=True)
    with pytest.raises(ValueError, match="recent_cells"):
        TrainConfig(recent_cells=True, rollout_policy="policy")


def test_a_recent_cells_worker_trains_a_29_plane_server(tmp_path):
    # A real server and worker over loopback: the worker's 29-plane gradients, played and
    # replayed, fit the server's 29-plane weights, and its frames carry the plane.
    config = FAST.replace(recent_cells=True, envs_per_worker=2,
                          demonstrator_agent="rule-based", imitation_replay=1,
                          replay_capacity=100)
    srv = ServerThread("tcp://127.0.0.1:*", tmp_path,
                       weights=initial_weights(8, seed=0, planes=plane_count(True)))
    try:
        worker = Worker(config, "demonstrator", "demo-recent", srv.endpoint, seed=3)
        summary = worker.run(max_updates=4, give_up_after_s=10)
    finally:
        srv.stop()
    # Two played updates, each followed by a replayed one over stored 29-plane frames.
    assert (summary.updates, summary.replayed, summary.refused) == (4, 2, 0)
    assert worker.replay.size == 2 * 2 * config.t_max
    assert srv.server.version >= 4
    assert worker.model.planes == 29
    assert torch.as_tensor(worker.collector.buffer[:, :, P_RECENT]).abs().sum() > 0


def test_the_plane_shows_the_rule_based_teachers_memory_at_each_of_its_decisions():
    # What the plane is for: at every move a rule-based demonstrator teaches, plane 28
    # holds exactly the cells in the agent's memory of its last moves (oldest first in
    # `memory[MEM_RECENT:MEM_RECENT + count]`), the latest visit of a cell giving its age.
    from env.compiled.rule_based import MEM_COUNT, MEM_RECENT
    from workers.actors import ExpertActor

    config = FAST.replace(demonstrator_agent="rule-based", recent_cells=True)
    seeds = np.random.SeedSequence(8)
    matches = [KernelMatch("mini", "static", child(seeds, GAMES, g), recent_cells=True)
               for g in range(2)]
    expert = ExpertActor(config, matches, seeds, np.random.default_rng(0))
    checked, lit = 0, 0

    def act(x, games):
        nonlocal checked, lit
        for k, g in enumerate(games):
            memory = expert.experts[g].memory
            fresh = expert.seated[g] != matches[g].episodes  # reset at this move
            cells = [] if fresh else memory[MEM_RECENT:MEM_RECENT + memory[MEM_COUNT]].tolist()
            expected = np.zeros((8, 8), np.float32)
            for age, cell in enumerate(reversed(cells), 1):
                if expected[divmod(cell, 8)] == 0:
                    expected[divmod(cell, 8)] = (RECENT_CELLS + 1 - age) / RECENT_CELLS
            np.testing.assert_array_equal(x[k, P_RECENT].numpy(), expected)
            checked += 1
            lit += len(cells) == RECENT_CELLS
        return expert(x, games)

    collector = BatchCollector(matches, t_max=10)
    episodes = 0
    for _ in range(30):
        episodes += sum(len(s.episodes) for s in collector.collect(act))
    assert checked > 300
    assert lit > 100 and episodes > 0


def test_a_recent_cells_run_starts_its_server_from_29_plane_weights(tmp_path):
    from workers.launch.supervisor import make_server

    server = make_server(TrainConfig(recent_cells=True), str(tmp_path))
    try:
        assert server.weights()["conv.0.weight"].shape[1] == plane_count(True)
    finally:
        server.close()


def test_the_offline_check_records_and_imitates_the_29_planes():
    from experiments.diagnose import offline_imitation, record_planner

    record = record_planner(games=2, replans=0, demonstrator="rule-based", recent_cells=True)
    assert record.features.shape[1] == plane_count(True)
    assert (record.features[:, P_RECENT] > 0).any()
    points = offline_imitation(record, steps=4, points=2)
    assert len(points) == 2 and np.isfinite(points[-1].train_loss)
