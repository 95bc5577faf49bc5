"""Several games per worker (`BatchCollector`, `batch_loss`) and the random streams of the
workers (`workers.seeding`), on the real game and network (no server needed), plus one
worker with four games against a real server over loopback."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from env.constants import STOP
from workers.config import TrainConfig
from workers.model import FlatGradients, build_model, parameter_count
from benchmarks.single_game import collect, network_chooser
from workers.rollout import BatchCollector, Match, Segment, sample_actions
from workers.seeding import (ACTING, GAMES, TRAIN_ORIGIN, WORKER_ORIGIN, child, generator,
                             worker_sequence)
from workers.update import batch_inputs, batch_loss, compute_batch_gradients
from workers.worker import Worker

NOWHERE = "tcp://127.0.0.1:9"  # play_and_learn never talks to the server

# One torch thread, as every worker process runs (`worker_main`): on a busy 2-core machine
# two threads made a small batched forward a hundred times slower.
torch.set_num_threads(1)


def _same_segment(a: Segment, b: Segment) -> None:
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.rewards, b.rewards)
    assert (a.first_step, a.done, a.episodes) == (b.first_step, b.done, b.episodes)
    if a.next_features is None or b.next_features is None:
        assert a.next_features is None and b.next_features is None
    else:
        np.testing.assert_array_equal(a.next_features, b.next_features)


@pytest.mark.parametrize("terminal_prediction", [False, True])
def test_one_game_per_worker_is_the_single_game_worker(terminal_prediction):
    # N = 1: the batched worker plays the very segments of `Match` + `collect` with
    # `network_chooser` (same boards, seats and sampled actions from the same streams) and
    # pushes the very gradient `compute_gradients` gives for each of them.
    # In fp32, as the paper's worker computed (the default, auto, is bf16 on a CPU with
    # bfloat16 units; its agreement with fp32 is tested below).
    cfg = TrainConfig(envs_per_worker=1, t_max=12, terminal_prediction=terminal_prediction,
                      precision="fp32")
    seeds = np.random.SeedSequence(11)
    worker = Worker(cfg, "a3c", "w", NOWHERE, seed=seeds)
    # The worker's network keeps its convolutions channels-last (a memory layout, faster
    # here); the reference network does too, so that even the rounding is the same.
    reference_model = build_model(8, terminal_prediction).use_channels_last()
    reference_model.load_state_dict(worker.model.state_dict())
    flat = FlatGradients(reference_model)
    match = Match(cfg.game, cfg.opponent, child(seeds, GAMES, 0))
    choose = network_chooser(reference_model, generator(seeds, ACTING))
    estimate = float(match.config.max_steps)
    saw_done = saw_open = False
    for _ in range(12):
        segments, grads, stats = worker.play_and_learn()
        expected = collect(match, choose, cfg.t_max)
        assert len(segments) == 1
        _same_segment(segments[0], expected)
        if expected.done:
            estimate = float(expected.first_step + len(expected))
        want, want_stats = compute_batch_gradients(reference_model, [expected], cfg, "a3c", estimate,
                                             flat)
        np.testing.assert_array_equal(grads.vector, want.vector)
        assert stats == want_stats
        saw_done |= expected.done
        saw_open |= not expected.done
    assert saw_done and saw_open  # both the bootstrap and the episode-end cases were covered


def test_games_are_independent_and_a_finished_game_restarts_alone():
    # Four games in lockstep: each game's segments are exactly what its own `Match` (from
    # its own stream) gives for the actions the batch chose, so no state, seat or feature
    # tracker leaks between games; a game whose episode ends closes its segment early and
    # starts its next episode while the others play on.
    cfg = TrainConfig(envs_per_worker=4, t_max=10)
    seeds = np.random.SeedSequence(5)
    worker = Worker(cfg, "a3c", "w", NOWHERE, seed=seeds)
    twins = [Match(cfg.game, cfg.opponent, child(seeds, GAMES, g)) for g in range(4)]
    assert len({m.state.board for m in worker.matches}) == 4  # own boards
    restarted_alone = False
    for _ in range(15):
        segments = worker.collector.collect(worker.act)
        for g, seg in enumerate(segments):
            queue = seg.actions.tolist()
            mine = collect(twins[g], lambda f, s, a: queue.pop(0) if queue else STOP, cfg.t_max)
            _same_segment(seg, mine)
            assert worker.matches[g].learner == twins[g].learner
        ended = [s.done and len(s) < cfg.t_max for s in segments]
        if any(ended) and not all(s.done for s in segments):
            restarted_alone = True
            for g, seg in enumerate(segments):
                if ended[g]:
                    assert worker.matches[g].state.step_count == 0  # its new episode waits
    assert restarted_alone


def test_batch_loss_is_the_mean_of_the_per_frame_terms():
    # Three hand-made segments (lengths 3, 5, 2; the second ends its episode) and the loss
    # computed frame by frame with plain formulas: every term is a mean over all 10 frames,
    # each segment's returns run back from its own bootstrap.
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    model = build_model(8, terminal_head=True, seed=3)
    cfg = TrainConfig(gamma=0.9, value_coef=0.7, policy_coef=1.3, entropy_coef=0.05,
                      imitation_coef=0.4, terminal_coef=0.6, terminal_prediction=True)

    def planes(*shape):
        return rng.random((*shape, 28, 8, 8)).astype(np.float32)

    segs = [Segment(planes(3), np.array([0, 5, 2]), np.array([0, 0, 1], np.float32), 4, False,
                    planes(1)[0]),
            Segment(planes(5), np.array([1, 1, 3, 4, 0]), np.array([0, 0, 0, 0, -1], np.float32),
                    30, True, None),
            Segment(planes(2), np.array([2, 3]), np.array([0.5, 0], np.float32), 0, False,
                    planes(1)[0])]
    estimate = 50.0
    loss, stats = batch_loss(model, segs, cfg, "demonstrator", estimate)

    value_terms, policy_terms, entropy_terms, imitation_terms, tp_terms = [], [], [], [], []
    with torch.no_grad():
        for seg in segs:
            T = len(seg)
            out = model(torch.from_numpy(np.ascontiguousarray(seg.features)))
            R = 0.0 if seg.done else float(model(torch.from_numpy(seg.next_features)[None])
                                           .value[0])
            length = seg.first_step + T if seg.done else estimate
            for t in reversed(range(T)):
                R = float(seg.rewards[t]) + cfg.gamma * R
                v = float(out.value[t])
                logp = F.log_softmax(out.logits[t].double(), 0).numpy()
                a = int(seg.actions[t])
                value_terms.append((R - v) ** 2)
                policy_terms.append(-logp[a] * (R - v))
                entropy_terms.append(-(np.exp(logp) * logp).sum())
                imitation_terms.append(-logp[a])
                y = min((seg.first_step + t + 1) / length, 1.0)
                tp_terms.append((float(out.terminal[t]) - y) ** 2)
    means = [np.mean(x) for x in (value_terms, policy_terms, entropy_terms, imitation_terms,
                                  tp_terms)]
    assert len(value_terms) == 10
    total = (cfg.value_coef * means[0] + cfg.policy_coef * means[1]
             - cfg.entropy_coef * means[2] + cfg.imitation_coef * means[3]
             + cfg.terminal_coef * means[4])
    got = (stats.value, stats.policy, stats.entropy, stats.imitation, stats.terminal)
    assert got == pytest.approx(tuple(means), rel=1e-4, abs=1e-6)
    assert float(loss.detach()) == pytest.approx(total, rel=1e-4)


def test_sampling_a_batch_draws_what_choice_draws_row_by_row():
    probs = np.random.default_rng(1).random((40, 6)) ** 3
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    expected = [a.choice(6, p=row / row.sum()) for row in probs]
    assert sample_actions(probs, b).tolist() == expected


def test_collector_rows_are_the_frames_then_the_bootstraps():
    cfg = TrainConfig(envs_per_worker=3, t_max=6)
    worker = Worker(cfg, "a3c", "w", NOWHERE, seed=2)
    for _ in range(4):
        segments = worker.collector.collect(worker.act)
        x, boot = worker.collector.rows(segments)
        expected = np.concatenate([s.features for s in segments]
                                  + [s.next_features[None] for s in segments
                                     if s.next_features is not None])
        np.testing.assert_array_equal(x.numpy(), expected)
        for seg, row in zip(segments, boot):
            if seg.next_features is None:
                assert row == -1
            else:
                np.testing.assert_array_equal(x[row].numpy(), seg.next_features)


# -- random streams (issue 8, item 2) --------------------------------------------------------

def _fingerprint(worker: Worker) -> tuple:
    """The first boards, seats and sampled actions a worker would play (on the weights every
    worker gets from the server at a run's start)."""
    worker.model.load_state_dict(build_model(8, seed=0).state_dict())
    segments, _, _ = worker.play_and_learn()
    return tuple((m.learner, seg.actions.tobytes(), seg.features[0].tobytes())
                 for m, seg in zip(worker.matches, segments))


def test_workers_on_two_hosts_and_a_local_train_play_different_games(monkeypatch):
    # The streams the supervisor hands its processes: `train`'s slot a3c-0, and slot 0 of
    # `pi-a3c worker --count 2` on two hosts (the CLI's default ids hold host and pid), all
    # at the same run seed. Before SeedSequence they were all the integer 0.
    import workers.launch.supervisor as supervisor

    started = []

    class Recorder:
        """Stands in for the process start only, to read the arguments handed to it; the
        workers are then built for real from them."""

        def __init__(self, target, name, args):
            started.append((name, args[4]))
            self.exitcode = 0

        def start(self):
            pass

        def is_alive(self):
            return False

        def join(self, timeout=None):
            pass

    monkeypatch.setattr(supervisor.spawn_context(), "Process", Recorder)
    cfg = TrainConfig(max_restarts=0, seed=0)
    for host in ("hostA", "hostB"):
        supervisor.run_workers(cfg, "a3c", NOWHERE, 2, f"a3c-{host}-4242", 0,
                               echo=lambda line: None)
    sup = supervisor.Supervisor(cfg.replace(workers=2, demonstrators=0), echo=lambda l: None)
    for slot in sup.slots:
        sup._start_worker(slot)
    names = [name for name, _ in started]
    assert names == ["a3c-hostA-4242-0", "a3c-hostA-4242-1", "a3c-hostB-4242-0",
                     "a3c-hostB-4242-1", "a3c-0", "a3c-1"]
    prints = [_fingerprint(Worker(cfg, "a3c", name, NOWHERE, seed)) for name, seed in started]
    assert len(set(prints)) == len(prints)


def test_streams_are_reproducible_per_worker_and_distinct_per_component():
    cfg = TrainConfig(envs_per_worker=3)
    a = worker_sequence(3, TRAIN_ORIGIN, "a3c-0")
    assert _fingerprint(Worker(cfg, "a3c", "x", NOWHERE, a)) == \
        _fingerprint(Worker(cfg, "a3c", "x", NOWHERE, worker_sequence(3, TRAIN_ORIGIN, "a3c-0")))
    # Another restart, another origin, another run seed: other games.
    for other in (worker_sequence(3, TRAIN_ORIGIN, "a3c-0", restarts=1),
                  worker_sequence(3, WORKER_ORIGIN, "a3c-0"),
                  worker_sequence(4, TRAIN_ORIGIN, "a3c-0")):
        assert _fingerprint(Worker(cfg, "a3c", "x", NOWHERE, other)) != \
            _fingerprint(Worker(cfg, "a3c", "x", NOWHERE, a))
    # The acting stream, each game's boards and each opponent are distinct streams.
    worker = Worker(cfg, "a3c", "x", NOWHERE, a)
    firsts = [worker.rng.random()] + [m.rng.random() for m in worker.matches]
    firsts += [o.rng.random() for m in worker.matches for o in m.opponents]
    assert len(set(firsts)) == len(firsts)


def test_demonstrator_planner_seed_is_derived():
    # The planner client gets its own derived seed: the same worker streams plan the same
    # moves, other streams other moves (runs with --planner were unreproducible before).
    cfg = TrainConfig(envs_per_worker=2, t_max=3, rollouts=6, depth=3)

    def moves(seq):
        worker = Worker(cfg, "demonstrator", "d", NOWHERE, seq)
        return [s.actions.tolist() for s in worker.collector.collect(worker.act)]

    seq = worker_sequence(0, TRAIN_ORIGIN, "demo-0")
    assert moves(seq) == moves(worker_sequence(0, TRAIN_ORIGIN, "demo-0"))


def test_a_negative_run_seed_is_refused_with_its_name():
    with pytest.raises(ValueError, match="non-negative"):
        worker_sequence(-1, TRAIN_ORIGIN, "a3c-0")


def test_four_games_push_updates_of_the_right_size(tmp_path):
    # One worker with four games against a real server on loopback: each push carries the
    # whole gradient (every parameter) and the frames of all four segments.
    from tests.test_worker_server import ServerThread

    srv = ServerThread("tcp://127.0.0.1:*", tmp_path)
    try:
        cfg = TrainConfig(envs_per_worker=4, t_max=8, timeout_s=3.0)
        worker = Worker(cfg, "a3c", "a3c-four", srv.endpoint, seed=1)
        pushed = []
        original = worker.play_and_learn

        def spy():
            segments, grads, stats = original()
            pushed.append((len(segments), sum(len(s) for s in segments), grads.vector.size))
            return segments, grads, stats

        worker.play_and_learn = spy
        summary = worker.run(max_updates=3, give_up_after_s=10)
        assert summary.updates == 3 and summary.refused == 0
        assert all(n == 4 and size == parameter_count(worker.model) for n, _, size in pushed)
        assert all(4 <= frames <= 4 * cfg.t_max for _, frames, _ in pushed)
        assert summary.frames == sum(frames for _, frames, _ in pushed)
        assert srv.server.version >= 3
    finally:
        srv.stop()


def test_channels_last_is_the_same_network_to_rounding():
    plain = build_model(8, terminal_head=True, seed=4)
    fast = build_model(8, terminal_head=True, seed=4).use_channels_last()
    flat_plain, flat_fast = FlatGradients(plain), FlatGradients(fast)
    x = torch.rand(9, 28, 8, 8)
    for model in (plain, fast):
        out = model(x)
        (out.logits.square().sum() + out.value.sum() + out.terminal.sum()).backward()
    a, b = plain(x), fast(x)
    for u, v in zip(a, b):
        torch.testing.assert_close(u, v, rtol=1e-5, atol=1e-6)
    assert flat_fast.check()  # the flat .grad views survive the layout change
    np.testing.assert_allclose(flat_fast.flat.numpy(), flat_plain.flat.numpy(), rtol=1e-4,
                               atol=1e-6)


def test_bf16_is_the_same_network_to_bfloat16_rounding():
    # Mixed precision changes the arithmetic, not the network: float32 parameters, outputs
    # and gradients, which agree with fp32's to bfloat16's ~3 significant digits, and the
    # flat gradient views survive it.
    plain = build_model(8, terminal_head=True, seed=4).use_channels_last()
    mixed = build_model(8, terminal_head=True, seed=4).use_channels_last().use_precision("bf16")
    assert mixed.bf16 and not plain.bf16
    flat_plain, flat_mixed = FlatGradients(plain), FlatGradients(mixed)
    x = torch.rand(64, 28, 8, 8)
    outs = []
    for model in (plain, mixed):
        out = model(x)
        assert all(t.dtype == torch.float32 for t in out)
        (out.logits.logsumexp(1).sum() + out.value.square().sum() + out.terminal.sum()
         ).backward()
        outs.append(out)
    for u, v in zip(*outs):
        torch.testing.assert_close(v, u, rtol=0.05, atol=0.02)
    assert flat_mixed.check()
    assert all(p.grad.dtype == torch.float32 for p in mixed.parameters())
    g_plain, g_mixed = flat_plain.flat.numpy(), flat_mixed.flat.numpy()
    cosine = float(g_plain @ g_mixed / np.linalg.norm(g_plain) / np.linalg.norm(g_mixed))
    assert cosine > 0.99
    assert 0.9 < np.linalg.norm(g_mixed) / np.linalg.norm(g_plain) < 1.1
    assert not np.array_equal(g_plain, g_mixed)  # bf16 really ran


def test_the_acting_scope_reuses_the_weight_casts_without_changing_a_result():
    # One autocast region around a segment's acting forwards: the bf16 weight casts are
    # made once, and every forward gives exactly what it gives alone.
    model = build_model(8, seed=2).use_channels_last().use_precision("bf16")
    xs = [torch.rand(16, 28, 8, 8) for _ in range(3)]
    with torch.inference_mode():
        alone = [model(x) for x in xs]
        with model.precision_scope():
            scoped = [model(x) for x in xs]
    for a, b in zip(alone, scoped):
        torch.testing.assert_close(a.logits, b.logits, rtol=0, atol=0)
        torch.testing.assert_close(a.value, b.value, rtol=0, atol=0)
    fp32 = build_model(8, seed=2)
    with fp32.precision_scope():
        assert not torch.is_autocast_enabled("cpu")


def test_precision_names_are_checked_and_auto_follows_the_cpu():
    from workers.model import native_bf16, resolve_precision
    assert resolve_precision("fp32") == "fp32" and resolve_precision("bf16") == "bf16"
    assert resolve_precision("auto") == ("bf16" if native_bf16() else "fp32")
    # One game per worker (the paper's) runs faster in fp32 even with bfloat16 units.
    assert resolve_precision("auto", games=1) == "fp32"
    assert resolve_precision("auto", games=16) == resolve_precision("auto")
    assert resolve_precision("bf16", games=1) == "bf16"
    with pytest.raises(ValueError, match="precision"):
        resolve_precision("fp16")
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="half")


@pytest.mark.parametrize("game, opponent", [("mini", "rule-based"), ("ffa", "static"),
                                            ("team", "rule-based"), ("OneVsOne-v0", "random")])
def test_kernel_games_are_the_reference_games_in_every_config(game, opponent):
    # The worker's kernel-stepped games (fog, four players, opponents that observe) against
    # reference `Match`es from the same streams, fed the same actions: identical segments
    # and reports, segment after segment.
    from workers.rollout import KernelMatch

    seeds = np.random.SeedSequence(3)
    fast = [KernelMatch(game, opponent, child(seeds, GAMES, g)) for g in range(2)]
    slow = [Match(game, opponent, child(seeds, GAMES, g)) for g in range(2)]
    collector = BatchCollector(fast, t_max=8)
    rng = np.random.default_rng(0)
    episodes = 0
    for _ in range(12):
        segments = collector.collect(lambda x, games: rng.integers(6, size=len(games)))
        for twin, seg in zip(slow, segments):
            queue = seg.actions.tolist()
            _same_segment(seg, collect(twin, lambda f, s, a: queue.pop(0), 8))
            episodes += len(seg.episodes)
        assert [m.state for m in fast] == [m.state for m in slow]
    assert episodes > 0


@pytest.mark.parametrize("agent", ["rule-based", "mcts:8:d4"])
def test_an_expert_demonstrator_plays_its_agent_in_every_game(agent):
    # demonstrator_agent: each game's learner seat is played by its own agent (its own
    # seed under the game's slot), re-seated and reset at every new episode; the segments
    # are what a twin match with a twin agent plays, and the imitation term is on. (The
    # mcts agent plans for the seat it was given, so a missed re-seating shows.)
    from env.agents import ask, make_agent
    from env.observe import observe
    from workers.seeding import EXPERT, int_seed

    cfg = TrainConfig(envs_per_worker=3, t_max=15, demonstrator_agent=agent, demonstrators=1)
    seeds = np.random.SeedSequence(8)
    worker = Worker(cfg, "demonstrator", "d", NOWHERE, seed=seeds)
    twins = [Match(cfg.game, cfg.opponent, child(seeds, GAMES, g), discount=cfg.gamma)
             for g in range(3)]
    experts = [make_agent(agent, seed=int_seed(seeds, GAMES, g, EXPERT))
               for g in range(3)]
    seated = [-1] * 3

    def expert_choice(g):
        def choose(features, state, agent_id):
            if seated[g] != twins[g].episodes:
                experts[g].init_agent(agent_id, twins[g].config)
                experts[g].reset()
                seated[g] = twins[g].episodes
            obs = observe(state, agent_id)
            return int(ask(experts[g], obs, state))
        return choose

    episodes = 0
    for _ in range(40 if agent == "rule-based" else 60):
        segments, _, stats = worker.play_and_learn()
        for g, seg in enumerate(segments):
            _same_segment(seg, collect(twins[g], expert_choice(g), cfg.t_max))
            episodes += len(seg.episodes)
        assert stats.imitation > 0
    assert episodes >= 3  # episodes ended, so the re-seating was exercised


def test_visit_targets_are_the_searchs_visit_shares_behind_the_filter_too():
    from planner_service.mcts import SearchResult
    from workers.actors import visit_targets

    plans = [SearchResult(0, (30, 10, 10, 0, 20, 5), (0.0,) * 6, 0),
             SearchResult(2, (0, 0, 0, 0, 0, 0), (0.0,) * 6, 0)]
    t = visit_targets(plans, [0, 2])
    np.testing.assert_allclose(t[0], np.array([30, 10, 10, 0, 20, 5]) / 75, rtol=1e-6)
    np.testing.assert_array_equal(t[1], np.eye(6)[2])  # no visits: the action taken
    allowed = np.array([[False, True, True, True, True, False], [True] * 6])
    t = visit_targets(plans, [4, 2], allowed)
    np.testing.assert_allclose(t[0], np.array([0, 10, 10, 0, 20, 0]) / 40, rtol=1e-6)
    assert t.dtype == np.float32 and np.allclose(t.sum(1), 1)


def test_a_demonstrator_with_visit_targets_imitates_the_searchs_visit_shares():
    # imitation_target "visits": the segments keep each step's visit shares (rows of 1),
    # the actions are still the planner's, and the imitation term is the soft
    # cross-entropy of those shares (recomputed here from the segments).
    from workers.losses import soft_imitation_loss

    torch.manual_seed(0)
    cfg = TrainConfig(envs_per_worker=2, t_max=6, rollouts=12, depth=3,
                      imitation_target="visits")
    worker = Worker(cfg, "demonstrator", "d", NOWHERE, seed=5)
    before = {k: v.clone() for k, v in worker.model.state_dict().items()}
    segments, _, stats = worker.play_and_learn()
    assert all(s.targets is not None and s.targets.shape == (len(s), 6) for s in segments)
    targets = np.concatenate([s.targets for s in segments])
    assert np.allclose(targets.sum(1), 1) and (targets >= 0).all()
    assert (targets.max(1) < 1).any()  # shares, not one-hots
    worker.model.load_state_dict(before)  # (gradients only: the weights did not change)
    x, _ = batch_inputs(segments)
    with torch.no_grad():
        logits = worker.model(x).logits[:len(targets)]
    assert stats.imitation == pytest.approx(
        float(soft_imitation_loss(logits.float(), torch.from_numpy(targets))), rel=1e-3)
    plain = Worker(cfg.replace(imitation_target="action"), "demonstrator", "d", NOWHERE,
                   seed=5)
    assert all(s.targets is None for s in plain.play_and_learn()[0])
    with pytest.raises(ValueError, match="visit counts"):
        TrainConfig(imitation_target="visits", demonstrator_agent="rule-based")
    with pytest.raises(ValueError, match="imitation_target"):
        TrainConfig(imitation_target="q")


def test_an_unknown_demonstrator_agent_is_refused():
    with pytest.raises(ValueError, match="demonstrator_agent"):
        TrainConfig(demonstrator_agent="no-such-agent")
