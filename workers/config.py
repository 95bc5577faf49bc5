"""The training configuration: one frozen dataclass, filled from defaults, a TOML/YAML file
and command-line options (in rising priority)."""
from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

from parameter_server.schedule import left_of
from planner_service.settings import ROLLOUT_POLICIES, TIE_BREAKS, MCTSConfig

OPPONENTS = ("static", "rule-based")
PRECISIONS = ("fp32", "bf16", "auto")
"""`TrainConfig.precision` choices (`workers.model.resolve_precision`)."""
WEIGHT_INITS = ("default", "orthogonal")
"""How a fresh network's weights are drawn (`TrainConfig.weight_init`, `workers.model`)."""
ACTIVATIONS = ("relu", "prelu")
"""The network's nonlinearity (`TrainConfig.activation`, `workers.model`)."""
IMITATION_TARGETS = ("action", "visits")
"""`TrainConfig.imitation_target` choices."""
IMITATION_GATES = ("none", "margin", "q-gap", "halves")
"""`TrainConfig.imitation_gate` choices."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run (server, A3C workers, demonstrators) is built from."""

    game: str = "mini"
    """Game config name (``env.get_config``); the paper's Mini-Pommerman by default."""
    opponent: str = "static"
    """Opponent agent spec: ``static``, ``rule-based``, ``policy:RUN_DIR`` (a frozen copy of a
    trained network), ``playground:pkg.mod.Class``, ... (any ``env.agents`` spec)."""
    opponent_lapse: float = 0.0
    """Named variant, not in the paper (a curriculum of the opponent's strength): in training
    games each of the opponents' moves is replaced by Stop with this probability, drawn
    move by move from each game's own stream (a teammate never lapses). 1 makes any
    opponent the Static one (it never moves or bombs); 0 (the default) leaves it as it is.
    Evaluation always meets the opponent as it is; the training games' stats are against
    the lapsing one."""
    opponent_lapse_updates: int | None = None
    """With ``opponent_lapse``: the lapse falls linearly from ``opponent_lapse`` to 0 over
    this many server versions, then stays 0; None keeps it constant. Each worker reads it
    from the version of the weights it holds, so the workers of one ``pi-a3c train`` (or
    of one config) meet the same opponent at the same point of the run."""
    opponent_lapse_time_s: float | None = None
    """The same over this much training time (the server's, resumed sessions included, as
    its weights replies report it): one schedule for variants whose updates come at
    different rates. With more than one horizon set, the one further along sets the lapse
    (as for ``lr_decay_s`` / ``lr_decay_frames``)."""
    opponent_lapse_frames: int | None = None
    """The same over this many env frames (all roles, as the server counts them)."""
    train_layouts: str = "natural"
    """Named variant, not in the paper: how training games choose their start layouts.
    ``natural``: as the game draws them (on mini 2 in 3 games start adjacent, the short way
    round). ``stratified``: each game's layout drawn uniformly among adjacent, anti-diagonal
    and main-diagonal (two-agent games that draw their corners only), so the long way round,
    through wood, gets a third of the practice each instead of a sixth."""
    t_max: int = 20
    """Steps per rollout segment before an update (n of the n-step returns)."""
    gamma: float = 0.999
    """Discount factor (paper appendix)."""
    value_coef: float = 0.5
    """Weight of the value loss."""
    policy_coef: float = 1.0
    """Weight of the policy loss."""
    entropy_coef: float = 0.01
    """Weight of the entropy bonus (subtracted)."""
    imitation_coef: float = 1.0
    """lambda_PI: weight of the planner-imitation cross-entropy in demonstrator workers."""
    imitation_target: str = "action"
    """What a demonstrator imitates: "action", the paper's one-hot of the planner's chosen
    action; "visits" (named variant, not in the paper), the distribution of the search's
    visit counts over the actions (a soft target, as AlphaZero's policy target): where
    every action's value is about equal it asks for a flat policy instead of one noisy
    choice, and where some actions are deadly it asks for less of them. Planner
    demonstrators only (an agent spec has no visit counts)."""
    imitation_gate: str = "none"
    """Named variant, not in the paper: a planner demonstrator imitates only the moves where
    its search was decisive (`workers.actors.decisive`); the others still act and still
    count in its A3C loss, but add nothing to the imitation loss, whose mean stays over all
    the demonstrator's frames (so it weighs the share that passes). ``none`` (the paper:
    every move), ``margin`` (the most visited action leads the second by at least
    ``gate_threshold`` of the visits), ``q-gap`` (its Q beats every other visited action's
    by at least ``gate_threshold``) or ``halves`` (the search runs as two halves of
    ``rollouts // 2`` simulations with their own draws, acts on their summed visits, and
    the move is imitated when both halves chose the same action)."""
    demonstrator_fallback: str | None = None
    """Named variant, not in the paper: an agent spec (e.g. ``rule-based``) that a planner
    demonstrator acts as, and so teaches, wherever its search was not decisive by
    ``fallback_gate`` at ``fallback_threshold``; the search's choice stands where its
    values tell the actions apart. Every move is imitated. The search where it knows,
    a learnable agent where the search's choice would be rollout noise."""
    fallback_gate: str = "q-gap"
    """The test of a decisive search for ``demonstrator_fallback``: ``q-gap`` or
    ``margin`` (`planner_service.settings.decisive`)."""
    fallback_threshold: float = 0.1
    """Its bar (a difference of values for ``q-gap``, a share of the visits for
    ``margin``)."""
    gate_threshold: float = 0.2
    """The gate's bar: a share of the visits for ``margin``, a difference of values (the
    search's returns lie in [-1, 1]) for ``q-gap``; unused otherwise."""
    gate_floor: float = 0.0
    """Named variant, not in the paper: the imitation weight of a move that fails the
    ``imitation_gate``. 0 (the gate as such) drops it; a value in (0, 1) keeps it at that
    weight, so every move is imitated and the decisive ones count 1 / ``gate_floor`` times
    more: for a learner that learns its teacher's common, tied choices (Stop) and misses
    the rare decisive ones (the escapes and bombs that win; `pi-a3c analyze policy
    --teacher`)."""
    imitation_replay: int = 0
    """Named variant, not in the paper (`workers.replay`): after each of its own updates, a
    demonstrator pushes this many more, each the imitation term alone over ``t_max`` x
    ``envs_per_worker`` frames drawn from the last ``replay_capacity`` frames it imitated,
    so that a slow search's decisions weigh in more of the server's steps. 0 (the paper):
    none. Not with the action filter (a stored frame keeps no mask)."""
    demonstrator_plays: float = 1.0
    """Named variant, not in the paper (DAgger's mixture, Ross et al. 2011): the share of a
    demonstrator's moves that its planner (or agent) plays; on the rest the learner's own
    policy plays, sampled as an A3C worker samples it. Every move, whoever plays it, is
    imitated towards the demonstrator's choice in that state. 1 (the paper): the
    demonstrator plays every move, so the learner is taught only in the states its teacher
    reaches; below 1 it is also taught in the states its own policy leads to, where its
    mistakes are (a learner that imitates well on its teacher's games can still lose its
    own). Its A3C terms stay on the moves played."""
    replay_capacity: int = 20_000
    """Frames a demonstrator keeps for ``imitation_replay`` (about 7 kB each on mini)."""
    recent_cells: bool = False
    """Named variant, not in the paper: a 29th input plane with the learner's cells at its
    last 6 steps, the most recent brightest (`env.features.RecentCells`). What a teacher
    that avoids its recent cells (the rule-based agent) decides on and the 28 planes do
    not show. Every worker, the evaluator and a ``policy:`` agent of the run encode it
    (the checkpoint's first convolution says so). Not with ``rollout_policy`` ``policy``
    or ``leaf_value``: the planner's simulated states have no history."""
    terminal_prediction: bool = False
    """Add the A3C-TP head and loss (the authors' follow-up); off in the paper."""
    terminal_coef: float = 0.5
    """Weight of the terminal-prediction loss when it is on."""
    max_grad_norm: float | None = 40.0
    """Clip each worker's gradient to this L2 norm before pushing (not in the paper; a common
    A3C safeguard against a single exploding update); None (``none`` on the command line)
    disables."""
    lr: float = 1e-4
    """Adam learning rate at the server."""
    lr_decay_s: float | None = None
    """Not in this paper (the original A3C's practice): the server's learning rate falls
    linearly from ``lr`` to 0 over this much training time (the server's uptime, resumed
    sessions included), then stays 0. None (the paper): constant. A fixed horizon of its
    own rather than the budget, so a resumed run keeps its schedule."""
    lr_decay_frames: int | None = None
    """The same over this many env frames (all roles); with both set, the one further along
    sets the rate."""
    weight_init: str = "default"
    """How the server draws a fresh network (the paper names no init): ``default``,
    PyTorch's; ``orthogonal`` (a named variant), orthogonal weights with ReLU's gain and
    zero biases, the policy head at gain 0.01 (`workers.model.orthogonal_init`). Not with
    ``init_from``, whose weights are not drawn."""
    activation: str = "relu"
    """The nonlinearity after every convolution and the dense layer (the paper names none):
    ``relu``; ``prelu`` (a named variant), a ReLU whose negative side has a learned slope per
    channel or unit (He et al. 2015, starting at 0.25), so that no unit goes silent for
    every state and stops passing gradient, as every A3C network against Rule-based did
    (`docs/training.md`, "A network that stops responding"), while its slope is not 0:
    nothing keeps a learned slope from 0, and one of two PReLU A3C runs died anyway. The
    slopes are parameters: they travel with the weights, and a checkpoint's network is
    rebuilt from them alone.
    Every worker of a run must use the run's (the server refuses other weights' layout)."""
    init_from: str | None = None
    """Not in the paper: start the network from this checkpoint's weights (a file, a
    ``checkpoints/`` directory or a run directory: its newest), e.g. a policy trained
    against Static going on against Rule-based (a curriculum). The run still starts at
    version 0 with fresh Adam moments and counters, so its minutes and frames are its own;
    the weights must fit its network (board, input planes, heads). ``{seed}`` in the path
    stands for the run's seed (an experiment's seeds each go on from their own earlier
    run). A resumed run continues from its own checkpoints. None: fresh weights from
    ``seed``."""
    adam_eps: float = 1e-5
    """Adam epsilon (the paper found 1e-5 steadier than the default)."""
    weight_decay: float = 1e-5
    """Adam weight decay (L2)."""
    action_filter: bool = False
    """Not in the paper (named variant): mask every learner's policy to the actions
    `env.agents.safety` finds safe (an escape from every known blast remains), A3C workers sampling
    from the masked policy and their A3C terms computed on it, demonstrators taking the
    planner's most visited safe action. Evaluation then reports the network both with the
    filter and alone."""
    safety_coef: float = 0.0
    """Weight of the safe-action loss ``-log sum_{a safe} pi(a|s)`` on the unmasked policy,
    on every frame of every worker when ``action_filter`` is on (teaches the network the
    filter, so that it can act without it); 0 leaves it out."""
    max_staleness: int | None = None
    """Server drops gradients computed on weights more than this many versions old."""
    max_push_norm: float | None = 1e4
    """Server refuses a push whose gradient L2 norm exceeds this (finite but huge gradients
    would wreck Adam's second moment); None (``none``) accepts any finite push."""
    workers: int = 2
    """A3C (network-acting) worker processes."""
    demonstrators: int = 1
    """Demonstrator (planner-acting) worker processes."""
    envs_per_worker: int = 16
    """Games each worker (A3C or demonstrator) plays in lockstep: one batched acting
    forward per step for all of them, each game its own segment of at most t_max steps with
    its own bootstrap, one update over all the segments (batched actors inside a worker, as
    in PAAC/A2C; asynchronous across workers). 1 is the paper's one game per worker; 16,
    the default, is where the measured frames/s of a worker stop growing much on this
    machine (docs/benchmarks.md, Training)."""
    precision: str = "auto"
    """Arithmetic of the workers' network passes (acting and learning): "fp32"; "bf16",
    mixed precision (CPU autocast: convolutions and matrix products in bfloat16, parameters,
    gradients, losses and the server's Adam in float32); "auto", bf16 where the CPU has
    bfloat16 matrix units (AMX or AVX512-BF16) and a worker plays at least 4 games at once
    (`workers.model.BF16_MIN_GAMES`), fp32 otherwise. Not in the paper; about 1.3-1.4x the
    frames/s of a worker here at 16 games (docs/benchmarks.md), 0.62x at 1 game.
    Evaluation is always fp32."""
    demonstrator_agent: str | None = None
    """Not in the paper (named variant): what the demonstrators act with and imitate. None
    (``none``), the paper's: the MCTS planner. Otherwise an agent spec (`env.agents`, e.g.
    ``rule-based``) played in the learner's seat in the planner's place, with the same
    imitation and A3C terms: an expert demonstrator instead of a shallow search. Behind the
    action filter a forbidden choice of it is replaced by a random allowed action."""
    rollouts: int = 75
    """MCTS rollouts per demonstrator move (the paper: 75 or 150)."""
    hot_rollouts: int | None = None
    """Not in the paper (its footnote's suggestion; named variant): MCTS rollouts per move
    when a bomb, a flame or an opponent is within 3 cells of the demonstrator, ``rollouts``
    elsewhere (`planner_service.mcts.MCTSConfig.hot_rollouts`). None: ``rollouts`` always."""
    depth: int = 10
    """Steps of each MCTS rollout (the planner's default: one bomb fuse and its flames)."""
    ucb_c: float = math.sqrt(2)
    """The planner's UCB exploration constant (the paper's sqrt 2; `MCTSConfig.c`)."""
    rollout_policy: str = "random"
    """MCTS rollout policy: ``random`` (the paper), ``policy`` to roll out with the actor
    network (PI-A3C-NN; in-process planner only) or ``rule-based``."""
    leaf_value: bool = False
    """Named variant, not in the paper (AlphaZero-style): the planner values a rollout that
    reaches ``depth`` undecided by the worker's own critic (its current weights) instead of
    0 (`planner_service.settings.MCTSConfig.leaf_value`). In-process planner only; the
    Python search, in waves of 8 simulations per critic call."""
    leaf_progress: float = 0.0
    """Named variant, not in the paper: the planner values a rollout that reaches ``depth``
    undecided by this weight times its progress towards the nearest enemy (from where the
    rollout began, over the board it left; a path through wood costing more;
    `planner_service.settings.MCTSConfig.leaf_progress`); 0 (the paper) values it 0. In
    [0, 1]; not with ``leaf_value``."""
    tie_break: str = "lowest"
    """How the planner chooses among equally visited, equally valued root actions:
    ``lowest`` action index (the search's old rule, which favours Stop) or ``random``
    (named variant; `planner_service.settings.MCTSConfig.tie_break`)."""
    planner: str | None = None
    """Planner service endpoint for demonstrators; None plans in-process."""
    seed: int = 0
    """Base seed: the initial weights and every worker's games derive from it."""
    bind: str = "tcp://127.0.0.1:*"
    """Server socket (gradients in, weights out) of ``pi-a3c train``; ``*`` picks a free port,
    which the server writes to ``RUN_DIR/server.json`` for the workers and ``pi-a3c stats``."""
    stats_bind: str = "tcp://127.0.0.1:*"
    """Server stats socket (JSON snapshots)."""
    run_dir: str | None = None
    """Run directory: config, metrics, checkpoints, logs; None makes ``runs/train-<time>``."""
    duration_s: float | None = None
    """Stop training after this many seconds; None runs until Ctrl-C."""
    checkpoint_every_s: float = 60.0
    """Seconds between periodic checkpoints."""
    resume: str | None = None
    """Checkpoint file to continue from."""
    max_restarts: int = 5
    """Restarts the supervisor grants each worker slot before giving up on it."""
    progress_every_s: float = 5.0
    """Seconds between progress lines of ``pi-a3c train``."""
    timeout_s: float = 10.0
    """Bound on every wait for the server (a worker reconnects after it)."""
    heartbeat_s: float = 2.0
    """A worker busy this long without a message to the server sends a heartbeat."""
    max_frames: int | None = None
    """Frame budget: stop training once the server has counted this many env frames (all
    roles, a resumed run's earlier frames included); None: no frame budget."""
    eval_every_s: float = 0.0
    """Evaluation during training: every this many seconds a separate low-priority process
    pulls the server's current weights and plays ``eval_games`` fresh games per acting mode
    against ``opponent``, appending rows to ``RUN_DIR/eval.csv`` (0: no evaluation)."""
    eval_games: int = 20
    """Games per acting mode (greedy and sampled) of each evaluation."""
    eval_nice: int = 10
    """Niceness the evaluator process adds to itself (os.nice), so that evaluation takes the
    CPU that training leaves."""
    eval_layouts: str = "natural"
    """How evaluation games choose their start layouts: ``natural`` (as the game draws
    them) or ``stratified`` (equal shares of adjacent, anti-diagonal and main-diagonal
    starts on mini). Win rates per layout are reported either way."""
    eval_also: str = ""
    """Other game configs the evaluator plays each round as well, comma-separated, with the
    same number of games (e.g. ``OneVsOne-v0``: mini's board, always the main diagonal);
    each must have the training game's board size."""
    keys: str | None = None
    """Key folder (``pi-a3c keys generate``): CURVE for the server, stats and planner
    sockets; the server loads its pair and allow-list, workers ``server.key`` and their own
    pair ``clients/KEY_NAME``. None: no keys (loopback only unless ``insecure``)."""
    key_name: str = "client"
    """The client key pair a worker uses from ``keys``."""
    planner_keys: str | None = None
    """Key folder of the planner service when it has its own (default: ``keys``)."""
    insecure: bool = False
    """Let the server listen beyond loopback without keys (a warning line says so)."""

    def __post_init__(self) -> None:
        # Everything is checked here, before any process starts: a mistake found by a worker
        # would only reach that worker's log (and the server's, for the game).
        _check_numbers(self)
        for name, choices in CHOICES.items():
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {', '.join(choices)}, got "
                                 f"{getattr(self, name)!r}")
        if self.rollout_policy == "policy" and self.planner is not None:
            raise ValueError("rollout_policy 'policy' needs the in-process planner (the "
                             "planner service has no copy of the network); drop --planner")
        if not (self.safety_coef >= 0 and math.isfinite(self.safety_coef)):
            raise ValueError(f"safety_coef must be a finite number >= 0, got {self.safety_coef}")
        if self.safety_coef and not self.action_filter:
            raise ValueError("safety_coef needs action_filter (the loss is on its masks)")
        _check_names(self)
        _check_planner(self)
        _check_endpoints(self)
        if self.resume is not None and not Path(self.resume).exists():
            raise ValueError(f"resume: {self.resume} does not exist")
        if (self.init_from is not None and self.resume is None
                and "{seed}" not in self.init_from and not Path(self.init_from).exists()):
            # With a {seed} in it the path is the run's own (`init_path`): checked when the
            # run starts (`with_start_paths`). A resumed run does not read it.
            raise ValueError(f"init_from: {self.init_from} does not exist")
        if self.init_from is not None and self.weight_init != "default":
            raise ValueError("weight_init draws fresh weights; init_from loads them instead "
                             "(choose one)")
        if self.run_dir is not None and Path(self.run_dir).exists() and not Path(
                self.run_dir).is_dir():
            raise ValueError(f"run_dir: {self.run_dir} exists and is not a directory")
        if not 0 <= self.eval_nice <= 19:
            raise ValueError(f"eval_nice must be in 0..19, got {self.eval_nice}")
        _check_eval_also(self)
        _check_train_layouts(self)

    @property
    def soft_imitation(self) -> bool:
        """Whether a demonstrator's segments carry imitation targets beside the moves they
        played, and its imitation term is the soft cross-entropy to them: the search's visit
        shares (``imitation_target`` "visits"), choices behind a gate (a failed move's row
        is all zero), or the teacher's choices where the learner played
        (``demonstrator_plays`` below 1). The actors hand back `workers.rollout.Choices`
        exactly then, and the update reads this to know which loss to take."""
        return self.search_targets or self.demonstrator_plays < 1

    @property
    def search_targets(self) -> bool:
        """Whether a search demonstrator's own moves carry targets beside them (visit
        shares, or a gate's weights): the part of `soft_imitation` that `PlannerActor`
        hands back as `workers.rollout.Choices`."""
        return self.imitation_target == "visits" or self.imitation_gate != "none"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)


POSITIVE = ("t_max", "envs_per_worker", "rollouts", "hot_rollouts", "depth", "timeout_s",
            "heartbeat_s", "checkpoint_every_s", "progress_every_s", "lr", "adam_eps", "duration_s",
            "max_grad_norm", "max_push_norm", "max_frames", "eval_games", "replay_capacity",
            "lr_decay_s", "lr_decay_frames", "opponent_lapse_updates", "opponent_lapse_time_s",
            "opponent_lapse_frames")
"""Fields that must be > 0 (when set)."""
NON_NEGATIVE = ("workers", "demonstrators", "max_restarts", "seed", "value_coef",
                "policy_coef", "entropy_coef", "imitation_coef", "terminal_coef",
                "weight_decay", "max_staleness", "eval_every_s", "imitation_replay")
"""Fields that must be >= 0 (when set; ``eval_every_s`` 0 means no evaluation)."""


def eval_games_of(cfg: TrainConfig) -> list[str]:
    """The game configs an evaluation round plays: the training game, then ``eval_also``'s."""
    return [cfg.game] + [g.strip() for g in cfg.eval_also.split(",") if g.strip()]


def _check_eval_also(cfg: TrainConfig) -> None:
    from env import get_config

    size = get_config(cfg.game).board_size
    for name in eval_games_of(cfg)[1:]:
        try:
            other = get_config(name)
        except ValueError as exc:
            raise ValueError(f"eval_also: {exc}") from None
        if other.board_size != size:
            raise ValueError(f"eval_also: {name} is {other.board_size}x{other.board_size}; "
                             f"the network plays {size}x{size} ({cfg.game})")


def _check_train_layouts(cfg: TrainConfig) -> None:
    from env import get_config
    from env.board import draws_start_layouts

    game = get_config(cfg.game)
    if cfg.train_layouts == "stratified" and not draws_start_layouts(game):
        raise ValueError(f"train_layouts 'stratified' needs a two-agent game that draws its "
                         f"corners (mini); {cfg.game} "
                         + ("always starts in the same corners" if game.num_agents == 2
                            else f"has {game.num_agents} agents"))


def _check_numbers(cfg: TrainConfig) -> None:
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{f.name} must be a finite number, got {value}")
    for name in POSITIVE:
        value = getattr(cfg, name)
        if value is not None and value <= 0:
            raise ValueError(f"{name} must be positive, got {value}")
    for name in NON_NEGATIVE:
        value = getattr(cfg, name)
        if value is not None and value < 0:
            raise ValueError(f"{name} must be >= 0, got {value}")
    if not 0.0 < cfg.gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {cfg.gamma}")


def _check_names(cfg: TrainConfig) -> None:
    """The game, the opponent and the demonstrator's agent exist."""
    from env import get_config

    get_config(cfg.game)  # ValueError naming the known configs
    check_agent_spec(cfg.opponent, "opponent")
    if cfg.demonstrator_agent is not None:
        check_agent_spec(cfg.demonstrator_agent, "demonstrator_agent")
    if cfg.imitation_gate != "none" and cfg.demonstrator_agent is not None:
        raise ValueError(f"imitation_gate {cfg.imitation_gate!r} reads the planner's search; "
                         f"a demonstrator_agent has none (use 'none')")
    if cfg.demonstrator_fallback is not None:
        check_agent_spec(cfg.demonstrator_fallback, "demonstrator_fallback")
        if cfg.demonstrator_agent is not None or cfg.imitation_gate != "none":
            raise ValueError("demonstrator_fallback is for a planner demonstrator that "
                             "imitates every move: not with demonstrator_agent or an "
                             "imitation_gate")
    if cfg.recent_cells and (cfg.leaf_value or cfg.rollout_policy == "policy"):
        raise ValueError("recent_cells is not available with leaf_value or rollout_policy "
                         "'policy' (the planner would encode simulated states, which have "
                         "no history of the learner's cells)")
    if cfg.leaf_value and cfg.planner is not None:
        raise ValueError("leaf_value needs the critic in the demonstrator: plan in-process "
                         "(no planner service)")
    if cfg.imitation_gate == "halves" and cfg.rollouts < 2:
        raise ValueError("imitation_gate 'halves' needs rollouts >= 2")
    if cfg.imitation_gate == "halves" and cfg.hot_rollouts is not None and cfg.hot_rollouts < 2:
        raise ValueError("imitation_gate 'halves' needs hot_rollouts >= 2 (or none)")
    if not cfg.gate_threshold >= 0:
        raise ValueError(f"gate_threshold must be >= 0, got {cfg.gate_threshold}")
    if not 0.0 <= cfg.gate_floor < 1.0:
        raise ValueError(f"gate_floor must be in [0, 1), got {cfg.gate_floor}")
    if cfg.gate_floor and cfg.imitation_gate == "none":
        raise ValueError("gate_floor weighs the moves that fail an imitation_gate; set one "
                         "(margin, q-gap or halves)")
    if cfg.imitation_replay and cfg.imitation_coef == 0:
        raise ValueError("imitation_replay needs imitation_coef > 0 (a replayed update is the "
                         "imitation term alone)")
    if not 0.0 <= cfg.opponent_lapse <= 1.0:
        raise ValueError(f"opponent_lapse must be in [0, 1], got {cfg.opponent_lapse}")
    for horizon in LAPSE_HORIZONS:
        if getattr(cfg, horizon) is not None and cfg.opponent_lapse == 0:
            raise ValueError(f"{horizon} schedules opponent_lapse; set it above 0")
    if cfg.opponent_lapse > 0 and cfg.opponent == "static":
        raise ValueError("opponent_lapse turns moves into Stop; a static opponent only "
                         "stops already (choose another opponent, or lapse 0)")
    if not 0.0 <= cfg.demonstrator_plays <= 1.0:
        raise ValueError(f"demonstrator_plays must be in [0, 1], got {cfg.demonstrator_plays}")
    if cfg.demonstrator_plays < 1 and cfg.imitation_coef == 0:
        raise ValueError("demonstrator_plays below 1 needs imitation_coef > 0 (the "
                         "demonstrator's choices are then only taught, not all played)")
    if cfg.imitation_target == "visits" and cfg.demonstrator_agent is not None:
        raise ValueError("imitation_target 'visits' needs the planner's visit counts; a "
                         "demonstrator_agent has none (use 'action')")


PLANNER_FIELDS = {"rollouts": "rollouts", "depth": "depth", "c": "ucb_c",
                  "hot_rollouts": "hot_rollouts", "rollout_policy": "rollout_policy",
                  "tie_break": "tie_break", "leaf_value": "leaf_value",
                  "leaf_progress": "leaf_progress"}
"""`MCTSConfig` field -> the `TrainConfig` field a demonstrator's search takes it from."""


LAPSE_HORIZONS = ("opponent_lapse_updates", "opponent_lapse_time_s", "opponent_lapse_frames")
"""The schedules of `TrainConfig.opponent_lapse`, on the clocks a weights reply carries."""


def opponent_lapse_at(cfg: TrainConfig, version: int, trained_s: float = 0.0,
                      trained_frames: int = 0) -> float:
    """The training opponents' lapse (`TrainConfig.opponent_lapse`) for weights of server
    version ``version``, sent when the run had trained ``trained_s`` seconds and
    ``trained_frames`` env frames: constant, or falling linearly to 0 along whichever of
    its horizons (`LAPSE_HORIZONS`) is furthest along (as the server's learning rate falls:
    `parameter_server.schedule.left_of`)."""
    clocks = (version, trained_s, trained_frames)
    return cfg.opponent_lapse * left_of(
        (now, getattr(cfg, horizon)) for horizon, now in zip(LAPSE_HORIZONS, clocks))


def init_path(cfg: TrainConfig) -> Path | None:
    """The checkpoint path a run starts its weights from (`TrainConfig.init_from`, its
    ``{seed}`` replaced by the run's seed), or None."""
    if cfg.init_from is None:
        return None
    return Path(cfg.init_from.replace("{seed}", str(cfg.seed)))


def with_start_paths(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with ``resume`` and ``init_from`` made absolute against this process's
    working directory, so that a server started in another directory (a Ray actor) reads
    the same files; and, for a run that does not resume, the checkpoint ``init_from`` names
    for it checked to exist before anything starts. A launcher calls this first."""
    changes = {name: os.path.abspath(getattr(cfg, name)) for name in ("resume", "init_from")
               if getattr(cfg, name) is not None}
    out = cfg.replace(**changes) if changes else cfg
    start = init_path(out)
    if start is not None and out.resume is None and not start.exists():
        raise ValueError(f"init_from: {start} does not exist (the run's seed is {out.seed})")
    return out


def planner_settings(cfg: TrainConfig, seed: int | None = None) -> MCTSConfig:
    """The settings of a planner demonstrator's searches. With the ``halves`` gate every move
    is two searches of half the simulations each (`workers.actors.PlannerActor`)."""
    values = {name: getattr(cfg, field) for name, field in PLANNER_FIELDS.items()}
    if cfg.imitation_gate == "halves":
        values["rollouts"] = cfg.rollouts // 2
        values["hot_rollouts"] = cfg.hot_rollouts // 2 if cfg.hot_rollouts else None
    return MCTSConfig(seed=seed, **values)


def _check_planner(cfg: TrainConfig) -> None:
    """The demonstrators' search settings pass `MCTSConfig`'s own checks (one set of rules
    for a search, wherever its settings come from), its messages naming this config's
    fields (``ucb_c``, not the search's ``c``)."""
    try:
        planner_settings(cfg)
    except ValueError as exc:
        message = str(exc)
        for name, field in PLANNER_FIELDS.items():
            if name != field and message.startswith(name + " "):
                message = field + message[len(name):]
        raise ValueError(message) from None


def check_agent_spec(spec: str, what: str = "") -> None:
    """ValueError (its message prefixed with ``what``, when given) unless ``spec`` (e.g.
    ``mcts:75``) names an agent that can be built. The agent is built once, so that its
    argument is checked too; a ``policy:RUN`` agent only has its run checked, as building it
    would load torch and a network here (the supervisor never imports torch)."""
    from env.agents import agent_names, make_agent  # every kind: see workers/__init__.py

    prefix = f"{what}: " if what else ""
    name, _, argument = spec.partition(":")
    if name not in agent_names():
        raise ValueError(f"{prefix}unknown agent {name!r}; known: {', '.join(agent_names())}")
    if name == "policy":
        run = argument.split(":")[0]
        if not run or not Path(run).exists():
            raise ValueError(f"{prefix}{spec!r} names no existing run directory or checkpoint")
        return
    try:
        make_agent(spec, seed=0).shutdown()
    except (ValueError, ImportError) as exc:
        raise ValueError(f"{prefix}{exc}") from None


def _check_endpoints(cfg: TrainConfig) -> None:
    from transport import EndpointError, check_endpoint, same_address

    check_endpoint(cfg.bind, bind=True, what="bind")
    check_endpoint(cfg.stats_bind, bind=True, what="stats_bind")
    if same_address(cfg.bind, cfg.stats_bind):
        raise EndpointError(f"stats_bind {cfg.stats_bind} is the address of bind "
                            f"{cfg.bind}; give each its own port")
    if cfg.planner is not None:
        check_endpoint(cfg.planner, bind=False, what="planner")


SERVER_AND_RUN_FIELDS = ("workers", "demonstrators", "lr", "lr_decay_s", "lr_decay_frames",
                         "init_from", "weight_init",
                         "adam_eps", "weight_decay",
                         "max_staleness", "max_push_norm", "bind", "stats_bind", "run_dir",
                         "duration_s",
                         "checkpoint_every_s", "resume", "progress_every_s", "max_frames",
                         "eval_every_s", "eval_games", "eval_nice", "eval_layouts", "eval_also",
                         "insecure")
"""Fields only ``pi-a3c train`` uses (the server's and the supervisor's); ``pi-a3c worker``
takes every other field."""
CHOICES = {"rollout_policy": ROLLOUT_POLICIES, "imitation_target": IMITATION_TARGETS,
           "precision": PRECISIONS, "weight_init": WEIGHT_INITS,
           "activation": ACTIVATIONS, "eval_layouts": ("natural", "stratified"),
           "train_layouts": ("natural", "stratified"),
           "imitation_gate": IMITATION_GATES, "tie_break": TIE_BREAKS,
           "fallback_gate": ("q-gap", "margin")}
"""Fields whose values are one of a fixed set (checked in `TrainConfig.__post_init__`; the
command line offers them as choices)."""


@functools.lru_cache(maxsize=1)
def field_docs() -> dict[str, str]:
    """Each `TrainConfig` field's docstring (the string under it in the class body), as one
    line of plain text: the command-line help is generated from them."""
    import ast
    import inspect

    body = ast.parse(inspect.getsource(TrainConfig)).body[0].body
    docs: dict[str, str] = {}
    for stmt, after in zip(body, body[1:]):
        if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
                and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)):
            docs[stmt.target.id] = " ".join(after.value.value.replace("``", "").split())
    return docs


_DURATION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*(ms|s|m|h)?\s*$")
_UNIT_S = {"ms": 1e-3, "s": 1.0, "m": 60.0, "h": 3600.0, None: 1.0}


def parse_duration(text: str | float | int) -> float:
    """``"90"`` / ``"90s"`` / ``"30m"`` / ``"1.5h"`` / ``"500ms"`` to seconds."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        seconds = float(text)
    else:
        match = _DURATION.match(str(text))
        if match is None:
            raise ValueError(f"not a duration: {text!r} (examples: 60s, 30m, 2h)")
        seconds = float(match.group(1)) * _UNIT_S[match.group(2)]
    if seconds <= 0:
        raise ValueError(f"duration must be positive, got {text!r}")
    return seconds


def parse_interval(text: str | float | int | None) -> float:
    """A period that may be off: ``0``, ``"0s"``, ``"off"`` or None give 0.0; anything else
    is a `parse_duration`."""
    if text is None or (isinstance(text, str) and text.strip().lower() in ("off", "")):
        return 0.0
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        if text == 0:
            return 0.0
    elif (match := _DURATION.match(str(text))) is not None and float(match.group(1)) == 0:
        return 0.0
    return parse_duration(text)


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The options in a TOML (``.toml``) or YAML (``.yaml``/``.yml``, when PyYAML is
    installed) file: a flat table of `TrainConfig` field names, or the same under ``[train]``
    (``t-max`` and ``t_max`` both name `TrainConfig.t_max`). ``duration`` and ``eval_every``
    may be given as text (``"30m"``) instead of ``duration_s`` and ``eval_every_s``. One
    reader serves the server and the training commands, so both take the same file forms."""
    from parameter_server.options import load_options
    return load_options(path, section="train")


def _coerce(name: str, value: Any, kind: str) -> Any:
    if value is None:
        if "None" not in kind:
            raise ValueError(f"{name} cannot be empty")
        return None
    if kind.startswith("bool"):
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be true or false, got {value!r}")
        return value
    if kind.startswith("int"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        return value
    if kind.startswith("float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{name} must be a number, got {value!r}")
        return float(value)
    if not isinstance(value, str):
        raise ValueError(f"{name} must be text, got {value!r}")
    return value


def build_config(file_values: Mapping[str, Any] | None = None,
                 overrides: Mapping[str, Any] | None = None) -> TrainConfig:
    """Defaults, then ``file_values`` (from `read_config_file`), then ``overrides`` (the
    options given on the command line). Unknown names and wrong types are refused."""
    kinds = {f.name: str(f.type) for f in fields(TrainConfig)}
    merged: dict[str, Any] = {}
    for source in (file_values or {}, overrides or {}):
        for key, value in source.items():
            key = key.replace("-", "_")
            if key == "duration":
                key, value = "duration_s", None if value is None else parse_duration(value)
            elif key == "eval_every":
                key, value = "eval_every_s", parse_interval(value)
            if key not in kinds:
                raise ValueError(f"unknown training option {key!r}; known: "
                                 f"{', '.join(sorted(kinds))}")
            merged[key] = _coerce(key, value, kinds[key])
    return TrainConfig(**merged)
