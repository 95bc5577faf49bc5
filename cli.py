"""The ``pi-a3c`` command line: builds configs and starts things; the logic lives in the packages."""
from __future__ import annotations

import click


def _weight_inits() -> list[str]:
    from workers.config import WEIGHT_INITS

    return list(WEIGHT_INITS)


def _activations() -> list[str]:
    from workers.config import ACTIVATIONS

    return list(ACTIVATIONS)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="pi-a3c")
def main() -> None:
    """PI-A3C: A3C with shallow-MCTS demonstrators on a fast Pommerman simulator."""
    # Once per process, before any command builds a network or calls compiled code: oneDNN's
    # cache size (children inherit it) and numba's disk cache checked against its sources.
    from workers.launch.processes import prepare_process

    prepare_process()


class _Endpoint(click.ParamType):
    """A ZeroMQ endpoint, checked (scheme, host, port) before anything binds or connects."""

    name = "endpoint"

    def __init__(self, bind: bool, none_ok: bool = False) -> None:
        self.bind = bind
        self.none_ok = none_ok

    def convert(self, value, param, ctx):
        from transport import EndpointError, check_endpoint
        if self.none_ok and isinstance(value, str) and value.lower() == "none":
            return "none"
        try:
            return check_endpoint(value, bind=self.bind, what="endpoint")
        except EndpointError as e:
            self.fail(str(e), param, ctx)


class _Seconds(click.ParamType):
    """A duration: ``90``, ``90s``, ``30m``, ``2h`` or ``500ms``, as seconds; with
    ``off_ok``, ``0`` or ``off`` too (a period that can be switched off)."""

    name = "duration"

    def __init__(self, off_ok: bool = False) -> None:
        self.off_ok = off_ok

    def convert(self, value, param, ctx):
        if isinstance(value, float):
            return value
        from workers.config import parse_duration, parse_interval
        try:
            return parse_interval(value) if self.off_ok else parse_duration(value)
        except ValueError as e:
            self.fail(str(e), param, ctx)


class _OrNone(click.ParamType):
    """``inner``, or ``none`` for a setting that can be switched off."""

    def __init__(self, inner: click.ParamType) -> None:
        self.inner = inner
        self.name = f"{inner.name}|none"

    def convert(self, value, param, ctx):
        if value is None or (isinstance(value, str) and value.lower() == "none"):
            return None
        return self.inner.convert(value, param, ctx)


def _check_output(path: str, what: str, directory: bool = False) -> None:
    """Refuse an output path that cannot be written before any work is done (a game played,
    a replay checked) rather than failing with a traceback after it."""
    import os
    from pathlib import Path

    target = Path(path)
    if directory:
        if target.exists() and not target.is_dir():
            raise click.ClickException(f"cannot write {what} into {path}: it is a file")
        # save_pngs creates the folder and its parents: the nearest existing one must do.
        parent = next(p for p in (target.resolve(), *target.resolve().parents) if p.exists())
    else:
        if target.is_dir():
            raise click.ClickException(f"cannot write {what} {path}: it is a directory")
        parent = target.resolve().parent
        if not parent.is_dir():
            raise click.ClickException(f"cannot write {what} {path}: directory {parent} "
                                       f"does not exist")
    if not parent.is_dir():
        raise click.ClickException(f"cannot write {what} {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise click.ClickException(f"cannot write {what} {path}: {parent} is not writable")


# Each command below is a thin wrapper: parse options, call into env/, planner_service/,
# workers/ or parameter_server/, print. Keep one command per block.

def _agent_specs(agents: str) -> list[str]:
    """The agent specs of a comma-separated ``--agents``, one per seat."""
    return [a.strip() for a in agents.split(",") if a.strip()]


def _one_torch_thread(specs: list[str]) -> None:
    """A network agent makes one small forward pass per move: more torch threads only
    contend with the other game processes (set before --procs forks them)."""
    if any(spec.startswith("policy:") for spec in specs):
        import torch
        torch.set_num_threads(1)


AGENT_KINDS_HELP = (
    "Agent kinds: static, random, safe-random, safe-static, rule-based[:N], mcts:N[:options] (the "
    "planner, N rollouts; options such as d20 for depth, docs/planner.md), "
    "policy:RUN_DIR[:greedy|sample] (a trained network), "
    "playground:package.module.Class (an agent written for the public playground).")


_progress_option = click.option(
    "--progress/--no-progress", default=True, show_default=True,
    help="Show progress on stderr: a bar on a terminal, a line every 10 s otherwise.")

@main.command("record", epilog=AGENT_KINDS_HELP)
@click.option("--config", "config_name", default="mini", show_default=True,
              help="Game config: mini, OneVsOne-v0, ffa or team.")
@click.option("--agents", default="random,static", show_default=True,
              help="Comma-separated agent specs, one per player (e.g. random,static).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the board; each agent's seed is derived from it.")
@click.option("--max-steps", type=int, default=None,
              help="Shorten the game's step limit (default: the config's).")
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True,
              help="Replay file (JSON) to write.")
@click.option("--visits/--no-visits", default=True, show_default=True,
              help="Keep the planner's visit counts per action (mcts agents) for the viewer.")
def record_command(config_name: str, agents: str, seed: int, max_steps: int | None,
                   out_path: str, visits: bool) -> None:
    """Play one game with the given agents and save it as a replay file."""
    import planner_service  # noqa: F401  (registers mcts)
    import workers  # noqa: F401  (registers policy)
    from env.replays.replay import describe_result, record_game
    specs = _agent_specs(agents)
    _check_output(out_path, "the replay")
    _one_torch_thread(specs)
    try:
        rep = record_game(config_name, specs, seed, max_steps=max_steps, visits=visits)
    except ValueError as e:
        raise click.ClickException(str(e)) from None
    try:
        rep.save(out_path)
    except OSError as e:
        raise click.ClickException(f"cannot write the replay {out_path}: {e}") from None
    click.echo(f"{describe_result(rep)}; saved {out_path}")


@main.command("replay")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--gif", "gif_path", type=click.Path(dir_okay=False), default=None,
              help="Write the game as an animated GIF here.")
@click.option("--png-dir", type=click.Path(file_okay=False), default=None,
              help="Write one PNG per step (step_0000.png, ...) into this folder.")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=8.0,
              show_default=True, help="Frames per second of the GIF.")
@click.option("--cell-px", type=click.IntRange(min=1), default=16, show_default=True,
              help="Pixels per board cell in the GIF and PNGs.")
@click.option("--render", is_flag=True, help="Animate the game as text in the terminal.")
@click.option("--delay", type=click.FloatRange(min=0), default=0.1, show_default=True,
              help="Seconds between frames of the --render animation.")
@click.option("--view-of", type=int, default=None,
              help="Draw what this agent sees (fog in team games) instead of the whole board.")
def replay_command(file: str, gif_path: str | None, png_dir: str | None, fps: float,
                   cell_px: int, render: bool, delay: float, view_of: int | None) -> None:
    """Replay a saved game exactly, check every step's digest, and optionally draw it."""
    from env.replays.render import animate_text, save_gif, save_pngs
    from env.replays.replay import ReplayError, check, describe_result, game_events, load
    try:
        rep = load(file)
    except ReplayError as e:
        raise click.ClickException(str(e)) from None
    agents = len(rep.start().agents)
    if view_of is not None and not 0 <= view_of < agents:
        raise click.BadParameter(f"{view_of} is not an agent of this {rep.config} game "
                                 f"(agents 0..{agents - 1})", param_hint="'--view-of'")
    if gif_path:
        _check_output(gif_path, "the GIF")
    if png_dir:
        _check_output(png_dir, "the PNGs", directory=True)
    # Drawing comes after checking, so a divergent replay is still drawn up to the divergence.
    result = check(rep)
    try:
        if render:
            animate_text(result.states, delay=delay, view_of=view_of)
        if gif_path:
            frames = save_gif(result.states, gif_path, fps=fps, cell_px=cell_px,
                              view_of=view_of)
            click.echo(f"wrote {gif_path} ({frames} frames)")
        if png_dir:
            paths = save_pngs(result.states, png_dir, cell_px, view_of=view_of)
            click.echo(f"wrote {len(paths)} PNGs to {png_dir}")
    except (OSError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(describe_result(rep))
    click.echo("events: " + ", ".join(f"{k} {v}" for k, v in game_events(result.states).items()))
    if result.ok:
        click.echo(f"digests: all {result.total} matched")
    else:
        click.echo(f"digests: {result.matched} of {result.total} matched; {result.error}")
        raise SystemExit(1)


@main.command("view")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", "out_path", type=click.Path(dir_okay=False), default=None,
              help="Write the page here (default: FILE with .html instead of .json).")
@click.option("--serve", "port", type=click.IntRange(0, 65535), default=None,
              help="Serve the page at http://127.0.0.1:PORT/ until Ctrl-C (0: any free "
                   "port) instead of writing it.")
@click.option("--title", default=None, help="Page title (default: config and agents).")
def view_command(file: str, out_path: str | None, port: int | None,
                 title: str | None) -> None:
    """Build a self-contained web page that plays a replay: the board with bombs, timers,
    flames and power-ups, each agent's ammo, blast strength and kick, the result, the
    planner's visit counts when the replay has them; play/pause, step, speed, a slider."""
    from pathlib import Path

    from env.replays.replay import ReplayError, load
    from env.replays.viewer import render_page, serve_page, viewer_data
    if out_path is not None and port is not None:
        raise click.UsageError("give --out or --serve, not both")
    try:
        rep = load(file)
        data = viewer_data(rep, title)
        page = render_page(data)
        # A replay that does not re-run to its digests is still shown (up to where it
        # diverges), but the command says so and fails, as `pi-a3c replay` does.
        bad = None if data["check_ok"] else f"{file}: replay check failed: {data['check']}"
        if port is not None:
            if bad:
                click.echo(f"warning: {bad}; the page shows it up to the divergence", err=True)
            serve_page(page, port, ready=lambda url: click.echo(
                f"serving {file} at {url} (Ctrl-C stops)", err=True))
        else:
            out = Path(out_path) if out_path else Path(file).with_suffix(".html")
            out.write_bytes(page.encode("utf-8"))
            click.echo(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB, "
                       f"{len(data['frames'])} frames)")
    except (ReplayError, OSError) as e:
        raise click.ClickException(str(e)) from None
    if bad:
        raise click.ClickException(f"{bad} (the page shows the game up to the divergence)")


@main.group("analyze")
def analyze_group() -> None:
    """Analyses: the exact suicide analysis of the game (no sampling), and what the MCTS
    demonstrator demonstrates (recorded games, offline imitation)."""


@analyze_group.command("suicide")
@click.option("--state", "state_path", type=click.Path(exists=True, dir_okay=False),
              default=None, help="State JSON file: analyse the agent laying a bomb there.")
@click.option("--agent", "agent_id", type=int, default=0, show_default=True,
              help="Agent of --state that lays the bomb.")
@click.option("--config", "config_name", default=None,
              help="Average over random starting boards of this config (ffa, OneVsOne-v0, "
                   "mini, team).")
@click.option("--boards", type=click.IntRange(min=1), default=100, show_default=True,
              help="Number of random boards for --config.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the random boards for --config.")
@click.option("--show-boards", type=int, default=1, show_default=True,
              help="With --config: also draw the arrival probabilities of this many boards.")
@click.option("--corridor", is_flag=True,
              help="The paper's corridor example (1-wide wood corridor, strength-10 bomb).")
@_progress_option
def analyze_suicide_command(state_path: str | None, agent_id: int, config_name: str | None,
                            boards: int, seed: int, show_boards: int, corridor: bool,
                            progress: bool) -> None:
    """Exact probability that an agent that just laid a bomb and then moves uniformly at
    random (5 non-bomb actions, everything else static) dies in its own blast."""
    from env.analysis import (describe, describe_boards, describe_corridor, load_state_file,
                              random_boards, suicide_after_bomb)
    from env.state import StateFormatError
    if sum((state_path is not None, config_name is not None, corridor)) != 1:
        raise click.UsageError("give exactly one of --state, --config or --corridor")
    try:
        if corridor:
            click.echo(describe_corridor())
        elif state_path is not None:
            state = load_state_file(state_path)
            click.echo(describe(state, suicide_after_bomb(state, agent_id)))
        else:
            from experiments.progress import Progress
            with Progress(boards, "boards", enabled=progress) as bar:
                summary = random_boards(config_name, boards, seed, on_board=bar.advance)
            click.echo(describe_boards(summary, show_boards=show_boards))
    except (ValueError, KeyError, StateFormatError) as e:
        raise click.ClickException(str(e)) from None


@analyze_group.command("endings", epilog=AGENT_KINDS_HELP)
@click.option("--agents", default="mcts:75:rule-based,rule-based", show_default=True,
              help="Comma-separated agent specs, one per seat.")
@click.option("--config", "config_name", default="mini", show_default=True,
              help="Game config.")
@click.option("--games", type=click.IntRange(min=1), default=40, show_default=True,
              help="Games to play.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Game i is played with seed SEED + i (its board and the agents' seeds).")
@click.option("--window", type=click.IntRange(min=1), default=6, show_default=True,
              help="Steps before each death in which the nearest other agent is measured.")
@_progress_option
def analyze_endings_command(agents: str, config_name: str, games: int, seed: int, window: int,
                            progress: bool) -> None:
    """How the games of a match end: each seat's W/T/L and its deaths by whose bomb, with
    how close the nearest other agent stood in the steps before each death (a planner
    that wins by its opponent's own bombs while standing next to it is taking its escape
    cells; one that waits never sees those deaths)."""
    from collections import Counter

    import planner_service  # noqa: F401  (registers the mcts agents)
    import workers  # noqa: F401  (registers policy: a trained network as a player)
    from env.endings import deaths_of, endings_report, outcome_of
    from env.replays.replay import record_game
    from experiments.progress import Progress

    specs = _agent_specs(agents)
    _one_torch_thread(specs)
    try:
        results = [Counter() for _ in specs]
        deaths = []
        with Progress(games, "games", enabled=progress) as bar:
            for g in range(games):
                rep = record_game(config_name, specs, seed=seed + g)
                for slot in range(len(specs)):
                    results[slot][outcome_of(rep, slot)] += 1
                deaths += deaths_of(rep, g, window)
                bar.advance()
    except ValueError as e:  # an unknown agent, a wrong seat count, a bad argument
        raise click.ClickException(str(e)) from None
    click.echo(f"{config_name}: {' vs '.join(specs)}, {games} games from seed {seed}")
    click.echo(endings_report(specs, results, deaths, games, window))


@analyze_group.command("policy")
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--mode", type=click.Choice(["greedy", "sample"]), default="greedy",
              show_default=True, help="Play the policy's most likely action, or sample it.")
@click.option("--opponent", default="static", show_default=True,
              help="The opponent's agent spec.")
@click.option("--config", "config_name", default="mini", show_default=True,
              help="Game config.")
@click.option("--games", type=click.IntRange(min=1), default=20, show_default=True,
              help="Games to play.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Match seed.")
@click.option("--teacher", default=None,
              help="An agent spec (the demonstrator's search, e.g. mcts:75:rule-based, or its "
                   "agent, e.g. rule-based) asked in every state the policy acts in: how "
                   "often the policy plays its choice there, and its cross-entropy to it.")
def analyze_policy_command(run_dir: str, mode: str, opponent: str, config_name: str,
                           games: int, seed: int, teacher: str | None) -> None:
    """What a trained policy (RUN_DIR's newest checkpoint) does with its moves: its
    action shares, the games it played with one action only, and the games whose state
    came back, with the cycle's length (see docs/results.md); with --teacher, how well it
    imitates that teacher in the states its own games reach."""
    import torch

    from experiments.policy_actions import policy_actions

    torch.set_num_threads(1)
    try:
        result = policy_actions(f"policy:{run_dir}:{mode}", opponent, config_name, games, seed,
                                teacher)
    except ValueError as e:
        raise click.ClickException(str(e)) from None
    click.echo(result.summary())


@analyze_group.command("network")
@click.argument("sources", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--states", type=click.IntRange(min=2), default=2000, show_default=True,
              help="States of a random learner's games to measure the network on.")
@click.option("--opponent", default="rule-based", show_default=True,
              help="The opponent of those games.")
@click.option("--config", "config_name", default="mini", show_default=True, help="Game config.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the games.")
def analyze_network_command(sources: tuple[str, ...], states: int, opponent: str,
                            config_name: str, seed: int) -> None:
    """Whether each trained network (a run, checkpoints directory or checkpoint; its newest)
    still responds to the board: the share of each layer's ReLU units on for some state,
    the dense units whose output varies, the logits' spread and the greedy actions. A
    network none of whose dense units varies plays one fixed policy and cannot learn again
    (dead ReLUs; docs/training.md)."""
    import torch

    from experiments.network import network_report

    torch.set_num_threads(1)
    for source in sources:
        try:
            click.echo(network_report(source, states, opponent, config_name, seed).line())
        except ValueError as e:
            raise click.ClickException(str(e)) from None


@analyze_group.command("planner")
@click.option("--config", "config_name", default="mini", show_default=True, help="Game config.")
@click.option("--opponent", default="static", show_default=True, help="The planner's opponent.")
@click.option("--games", type=click.IntRange(min=2), default=40, show_default=True,
              help="Games the planner plays (the last fifth held out for the imitation check).")
@click.option("--rollouts", type=click.IntRange(min=1), default=75, show_default=True,
              help="MCTS rollouts per move.")
@click.option("--depth", type=click.IntRange(min=0), default=10, show_default=True,
              help="Steps of each rollout.")
@click.option("--replans", type=click.IntRange(min=0), default=8, show_default=True,
              help="Other seeds that plan every 10th state again (0: skip the noise check).")
@click.option("--steps", type=click.IntRange(min=0), default=5000, show_default=True,
              help="Supervised steps (batches of 20) of the offline imitation check.")
@click.option("--lr", "lrs", default="1e-4,1e-3", show_default=True,
              help="Comma-separated learning rates of the imitation check.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Seed of games and planner.")
@click.option("--demonstrator", default=None,
              help="An agent spec (e.g. rule-based, as --demonstrator-agent takes) to record "
                   "and imitate instead of the planner; its replans are fresh agents "
                   "(other seeds, no memory of the game).")
@click.option("--target", type=click.Choice(["action", "visits"]), default="action",
              show_default=True,
              help="What the offline check imitates: the chosen action (the paper's) or the "
                   "search's visit shares (--imitation-target visits).")
@click.option("--variant", "variants", multiple=True,
              help="The demonstrator funnel instead: measure this variant (an mcts:... agent "
                   "spec such as mcts:75:random-ties, or an agent spec such as rule-based; "
                   "repeat for more) and print one row per variant: W/T/L against static "
                   "and rule-based, ms per move, replan agreement, bomb share, gates, "
                   "offline learnability. --games is then the recorded games of each.")
@click.option("--match-games", type=click.IntRange(min=0), default=100, show_default=True,
              help="With --variant: games against each opponent for W/T/L.")
@click.option("--procs", type=click.IntRange(min=1), default=1, show_default=True,
              help="With --variant: processes for the W/T/L games.")
@click.option("--json", "as_json", is_flag=True, help="With --variant: print JSON rows.")
@click.option("--recent-cells", is_flag=True,
              help="Record and imitate with the recent-cells plane (29 planes, as "
                   "--recent-cells trains): how much of the choice the board and the "
                   "learner's last 6 cells fix.")
def analyze_planner_command(config_name: str, opponent: str, games: int, rollouts: int,
                            depth: int, replans: int, steps: int, lrs: str, seed: int,
                            demonstrator: str | None, target: str, variants: tuple[str, ...],
                            match_games: int, procs: int, as_json: bool,
                            recent_cells: bool) -> None:
    """What the MCTS demonstrator (or --demonstrator AGENT) chooses, how much of it is
    noise, and whether the network can learn it offline (see docs/results.md); with
    --variant, the same measured for several variants, one row each (the funnel)."""
    import torch

    from experiments.diagnose import analyze_planner

    try:
        rates = [float(x) for x in lrs.split(",") if x.strip()]
    except ValueError:
        raise click.BadParameter(f"not a list of numbers: {lrs!r}", param_hint="--lr") from None
    if not rates or not all(r > 0 for r in rates):
        raise click.BadParameter("give at least one positive learning rate", param_hint="--lr")
    torch.set_num_threads(1)
    if variants and recent_cells:
        raise click.BadParameter("the funnel (--variant) measures 28 planes; use "
                                 "--recent-cells with one --demonstrator",
                                 param_hint="--recent-cells")
    if variants:
        import json

        from experiments.funnel import run_funnel
        from workers.config import check_agent_spec

        for variant in variants:
            try:
                check_agent_spec(variant)
            except ValueError as exc:
                raise click.BadParameter(str(exc), param_hint="--variant") from None
        rows, table = run_funnel(list(variants), config_name, match_games, games, replans,
                                 steps, rates[-1], seed, procs,
                                 echo=lambda line: click.echo(line, err=True))
        click.echo(json.dumps([r.to_dict() for r in rows], indent=2) if as_json else table)
        return
    if demonstrator is not None:
        from workers.config import check_agent_spec

        try:
            check_agent_spec(demonstrator)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--demonstrator") from None
    click.echo(analyze_planner(config_name, opponent, games, rollouts, depth, seed, steps, rates,
                               replans=replans, echo=lambda line: click.echo(line, err=True),
                               demonstrator=demonstrator, target=target,
                               recent_cells=recent_cells))


@main.command("play", epilog=AGENT_KINDS_HELP)
@click.option("--config", "config_name", default="mini", show_default=True,
              help="Game config: mini, OneVsOne-v0, ffa or team.")
@click.option("--agents", default="rule-based,static", show_default=True,
              help="Comma-separated agent specs, one per player slot (e.g. mcts:75,static; "
                   "the kinds are listed below).")
@click.option("--games", type=click.IntRange(min=1), default=100, show_default=True,
              help="Games to play.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Match seed; game i's board and agents are seeded from (seed, i).")
@click.option("--procs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes; results equal a serial run's.")
@click.option("--render", is_flag=True, help="Show every game in the terminal (one process).")
@click.option("--delay", type=float, default=0.1, show_default=True,
              help="Seconds between rendered frames.")
@click.option("--color/--no-color", default=True, show_default=True,
              help="ANSI colours in rendered frames.")
@click.option("--json", "as_json", is_flag=True, help="Print the statistics as JSON.")
@_progress_option
def play_command(config_name: str, agents: str, games: int, seed: int, procs: int,
                 render: bool, delay: float, color: bool, as_json: bool,
                 progress: bool) -> None:
    """Play a match and print win/tie/loss, death and suicide counts per agent slot."""
    import json

    import planner_service  # noqa: F401  (registers the planner's agents, e.g. mcts)
    import workers  # noqa: F401  (registers policy: a trained network as a player)
    from env.play import run_games, text_renderer
    from experiments.progress import Progress
    specs = _agent_specs(agents)
    _one_torch_thread(specs)
    try:
        with Progress(games, "games", enabled=progress and not render) as bar:
            stats = run_games(config_name, specs, games, seed, procs=procs,
                              preload=("planner_service", "workers"),
                              on_game=lambda _i, _record: bar.advance(),
                              render=text_renderer(delay=delay, color=color) if render
                              else None)
    except ValueError as e:
        raise click.ClickException(str(e)) from None
    click.echo(json.dumps(stats.to_dict(), indent=2) if as_json else stats.summary())


@main.group("keys")
def keys_group() -> None:
    """CURVE keys for the server, stats socket and planner service (see deploy/README.md)."""


@keys_group.command("generate")
@click.argument("directory", type=click.Path(file_okay=False))
@click.option("--client", "clients", multiple=True,
              help="A client key pair to create (repeat for several; default: one named "
                   "'client'). Existing keys are kept, so this also adds clients later.")
@click.option("--overwrite", is_flag=True,
              help="Replace an existing server key pair (every client must get the new "
                   "server.key).")
@click.option("--role", type=click.Choice(["worker", "stats"]), default="worker",
              show_default=True,
              help="The role of the client keys written: 'worker' may use every socket, "
                   "'stats' only the read-only stats socket.")
def keys_generate_command(directory: str, clients: tuple[str, ...], overwrite: bool,
                          role: str) -> None:
    """Write DIRECTORY/server.key(_secret) and DIRECTORY/clients/NAME.key(_secret)."""
    from transport.security import DEFAULT_CLIENTS, KeysError, generate_keys
    try:
        written = generate_keys(directory, clients or DEFAULT_CLIENTS, overwrite=overwrite,
                                role=role)
    except (KeysError, OSError) as e:
        raise click.ClickException(str(e)) from None
    for name, path in written.items():
        click.echo(f"wrote {name}: {path} (+ {path.name}_secret)"
                   + (f", role {role}" if name != "server" else ""))
    if not written:
        click.echo("all keys existed already; nothing written")


def _load_keys(directory: str | None, side: str, name: str = "client"):
    """ServerKeys or ClientKeys from a key folder (None without one), errors as CLI errors."""
    if directory is None:
        return None
    from transport.security import KeysError, load_client_keys, load_server_keys
    try:
        return load_server_keys(directory) if side == "server" else load_client_keys(
            directory, name)
    except KeysError as e:
        raise click.ClickException(str(e)) from None


def _server_options_file(ctx: click.Context, _param: click.Parameter, value: str | None
                         ) -> None:
    """Eager callback: the file's options become the server command's defaults."""
    if value is None:
        return
    from parameter_server.options import load_options
    try:
        options = load_options(value)
    except (OSError, ValueError) as e:
        raise click.BadParameter(str(e)) from None
    # A file names options as the command line does (config = --config -> config_name).
    names = {o.lstrip("-").replace("-", "_"): p.name for p in ctx.command.params for o in p.opts}
    unknown = sorted(set(options) - set(names))
    if unknown:
        raise click.BadParameter(f"unknown options in {value}: {', '.join(unknown)}")
    ctx.default_map = {**(ctx.default_map or {}), **{names[k]: v for k, v in options.items()}}


@main.command("server")
@click.option("--options", type=click.Path(exists=True, dir_okay=False), default=None,
              is_eager=True, expose_value=False, callback=_server_options_file,
              help="TOML/YAML file of this command's options (flat, or under [server]); "
                   "options given on the command line win.")
@click.option("--bind", default="tcp://127.0.0.1:5555", show_default=True,
              type=_Endpoint(bind=True),
              help="ZeroMQ endpoint of the ROUTER that workers push to (tcp://HOST:PORT; "
                   "tcp://0.0.0.0:PORT for other hosts, tcp://127.0.0.1:* for any free port).")
@click.option("--stats-bind", default="tcp://127.0.0.1:5556", show_default=True,
              type=_Endpoint(bind=True, none_ok=True),
              help="Endpoint of the live-stats socket ('none' to serve no stats).")
@click.option("--run-dir", type=click.Path(file_okay=False), default=None,
              help="Directory for metrics.csv, episodes.csv, TensorBoard events, "
                   "checkpoints/ and server.json (default: runs/server-<time>).")
@click.option("--config", "config_name", default="mini", show_default=True,
              help="Game config whose board size shapes the network (mini, OneVsOne-v0, ffa, "
                   "team).")
@click.option("--terminal-prediction", "terminal_head", is_flag=True,
              help="Include the A3C-TP terminal-prediction head in the network (use the same "
                   "flag on the workers).")
@click.option("--recent-cells", is_flag=True,
              help="A 29th input plane with the learner's last cells (use --recent-cells on "
                   "the workers too).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the initial weights.")
@click.option("--weight-init", type=click.Choice(_weight_inits()), default="default",
              show_default=True,
              help="How the initial weights are drawn: PyTorch's default, or orthogonal "
                   "(TrainConfig.weight_init).")
@click.option("--activation", type=click.Choice(_activations()), default="relu",
              show_default=True,
              help="The network's nonlinearity (TrainConfig.activation; use the same "
                   "--activation on the workers).")
@click.option("--lr", type=float, default=1e-4, show_default=True, help="Adam learning rate.")
@click.option("--lr-decay", type=_Seconds(), default=None,
              help="Let the learning rate fall linearly to 0 over this much uptime (e.g. 15m; "
                   "resumed sessions count).")
@click.option("--lr-decay-frames", type=click.IntRange(min=1), default=None,
              help="... or over this many env frames (the one further along sets the rate).")
@click.option("--eps", type=float, default=1e-5, show_default=True, help="Adam epsilon.")
@click.option("--weight-decay", type=float, default=1e-5, show_default=True,
              help="Adam weight decay (L2, as torch.optim.Adam).")
@click.option("--max-staleness", type=int, default=None,
              help="Drop gradients computed more than this many versions ago (default: keep "
                   "all).")
@click.option("--max-push-norm", type=_OrNone(click.FloatRange(min=0, min_open=True)),
              default=1e4, show_default=True,
              help="Refuse a push whose gradient L2 norm exceeds this ('none': accept any "
                   "finite push).")
@click.option("--checkpoint-every", type=float, default=300.0, show_default=True,
              help="Seconds between periodic checkpoints (0: only on shutdown).")
@click.option("--metrics-every", type=float, default=5.0, show_default=True,
              help="Seconds between metrics rows.")
@click.option("--keep-checkpoints", type=int, default=3, show_default=True,
              help="Checkpoints kept in the run directory (0 keeps all).")
@click.option("--resume", type=click.Path(exists=True), default=None,
              help="Continue from a checkpoint file, checkpoints/ directory or run directory.")
@click.option("--init-from", type=click.Path(exists=True), default=None,
              help="Start a new run from this checkpoint's weights (file, checkpoints/ or run "
                   "directory): version 0, fresh Adam state and counters (a curriculum).")
@click.option("--duration", default=None,
              help="Stop after this long (e.g. 90s, 30m, 2h; default: until Ctrl-C/SIGTERM).")
@click.option("--keys", "keys_dir", type=click.Path(file_okay=False), default=None,
              help="Key folder (pi-a3c keys generate): CURVE on both sockets, only the "
                   "client keys in its clients/ accepted.")
@click.option("--insecure", is_flag=True,
              help="Allow binding beyond loopback without --keys (a warning is logged).")
@click.option("--alive-after", type=float, default=60.0, show_default=True,
              help="Seconds of silence after which a worker is shown as gone.")
@click.option("--max-workers", type=click.IntRange(min=1), default=1024, show_default=True,
              help="Worker ids tracked at most (a new one beyond it replaces a gone one, or "
                   "is refused).")
@click.option("--quiet", is_flag=True, help="Log warnings only.")
def server_command(bind: str, stats_bind: str, run_dir: str | None, config_name: str,
                   terminal_head: bool, recent_cells: bool, seed: int, weight_init: str,
                   activation: str, lr: float,
                   lr_decay: float | None, lr_decay_frames: int | None, eps: float,
                   weight_decay: float,
                   max_staleness: int | None, max_push_norm: float | None,
                   checkpoint_every: float, metrics_every: float, keep_checkpoints: int,
                   resume: str | None, init_from: str | None, duration: str | None,
                   keys_dir: str | None, insecure: bool, alive_after: float, max_workers: int,
                   quiet: bool) -> None:
    """Run the parameter server: apply workers' gradients with one shared Adam, serve weights,
    live stats, metrics and checkpoints, until the duration ends or Ctrl-C / SIGTERM."""
    import logging
    import time
    from pathlib import Path

    from env.config import get_config
    from parameter_server.server import ParameterServer
    from workers.config import parse_duration
    from env.features import plane_count
    from workers.model import initial_weights
    logging.basicConfig(level=logging.WARNING if quiet else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if weight_init != "default" and (init_from or resume):
        raise click.UsageError("--weight-init draws fresh weights; --init-from and --resume "
                               "load them instead (choose one)")
    try:
        board_size = get_config(config_name).board_size
        duration_s = parse_duration(duration) if duration is not None else None
        server = ParameterServer(
            initial_weights(board_size, terminal_head, seed, plane_count(recent_cells),
                            weight_init, activation), bind,
            None if stats_bind.lower() == "none" else stats_bind,
            Path(run_dir or f"runs/server-{time.strftime('%Y%m%d-%H%M%S')}"), lr=lr, eps=eps,
            lr_decay_s=lr_decay,
            lr_decay_frames=lr_decay_frames,
            weight_decay=weight_decay, max_staleness=max_staleness,
            max_push_norm=max_push_norm,
            checkpoint_every_s=checkpoint_every, resume=Path(resume) if resume else None,
            init_from=Path(init_from) if init_from else None,
            metrics_every_s=metrics_every, keep_checkpoints=keep_checkpoints,
            keys=_load_keys(keys_dir, "server"), insecure=insecure, alive_after_s=alive_after,
            max_workers=max_workers)
    except (ValueError, KeyError, OSError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"server {server.endpoint} stats {server.stats_endpoint} run-dir "
               f"{server.run_dir} version {server.version} epoch {server.epoch}"
               f"{' CURVE' if keys_dir else ''}", err=True)
    from parameter_server.server import NonFiniteWeights
    try:
        final = server.run(duration_s=duration_s)
    except NonFiniteWeights as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"stopped at version {final['version']} after {final['updates']} updates; "
               f"checkpoint {server.last_checkpoint_path}"
               + (f"; could not finish: {'; '.join(server.close_failures)}"
                  if server.close_failures else ""), err=True)


@main.command("stats")
@click.option("--connect", default="tcp://127.0.0.1:5556", show_default=True,
              help="The server's stats endpoint (its --stats-bind), or a run directory whose "
                   "server.json names it.")
@click.option("--watch", is_flag=True, help="Refresh the table until Ctrl-C.")
@click.option("--interval", type=click.FloatRange(min=0), default=2.0, show_default=True,
              help="Seconds between refreshes with --watch.")
@click.option("--json", "as_json", is_flag=True, help="Print the raw JSON snapshot.")
@click.option("--timeout", type=click.FloatRange(min=0, min_open=True), default=5.0,
              show_default=True, help="Seconds to wait for the server's answer.")
@click.option("--keys", "keys_dir", type=click.Path(file_okay=False), default=None,
              help="Key folder of a server with CURVE (its server.key and our key pair).")
@click.option("--key-name", default="client", show_default=True,
              help="Which client key pair of --keys to use (clients/NAME.key_secret).")
def stats_command(connect: str, watch: bool, interval: float, as_json: bool,
                  timeout: float, keys_dir: str | None, key_name: str) -> None:
    """Show a running parameter server's live stats: version, updates/s, frames/s, and per
    role and worker episodes, win/tie/loss, suicides, reward, length and policy lag."""
    import json
    import time

    from parameter_server.client import (ProtocolError, ServerTimeout, StatsClient,
                                         stats_endpoint_of)
    from parameter_server.stats import format_table
    try:
        endpoint = stats_endpoint_of(connect)
    except (OSError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    failed = False
    with StatsClient(endpoint, timeout_s=timeout,
                     keys=_load_keys(keys_dir, "client", key_name)) as client:
        try:
            while True:
                try:
                    snap = client.snapshot()
                    if "error" in snap:  # the server answered, but with no snapshot
                        raise ProtocolError(f"the server at {endpoint} could not give its "
                                            f"stats: {snap['error']}")
                except (ServerTimeout, ProtocolError) as e:
                    if not watch:
                        raise click.ClickException(str(e)) from None
                    # Watching goes on (the server may come back); the exit code remembers.
                    failed = True
                    click.echo(str(e), err=True)
                    time.sleep(interval)
                    continue
                failed = False
                text = json.dumps(snap, indent=2) if as_json else format_table(snap)
                if watch and not as_json:
                    click.clear()
                click.echo(text)
                if not watch:
                    return
                time.sleep(interval)
        except KeyboardInterrupt:  # Ctrl-C is how --watch ends
            if failed:
                raise SystemExit(1) from None
            return


@main.command("planner")
@click.option("--bind", default="tcp://127.0.0.1:5557", show_default=True,
              type=_Endpoint(bind=True),
              help="ZeroMQ endpoint the service's ROUTER binds (e.g. tcp://0.0.0.0:5557).")
@click.option("--procs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Planner processes in the pool behind the endpoint.")
@click.option("--rollouts", type=click.IntRange(min=1), default=75, show_default=True,
              help="Default simulations per move (a request may override it).")
@click.option("--budget-ms", type=float, default=None,
              help="Default time budget per move in ms; replaces --rollouts when given.")
@click.option("--depth", type=click.IntRange(min=0), default=None,
              help="Default rollout depth in steps (the planner's default when omitted).")
@click.option("--rollout-policy", type=click.Choice(["random", "rule-based", "safe"]),
              default="random", show_default=True,
              help="Default rollout policy ('policy' needs the network: plan in-process).")
@click.option("--engine", type=click.Choice(["auto", "jit", "python"]), default="auto",
              show_default=True,
              help="Search engine: the compiled search (jit; random, rule-based and safe "
                   "rollouts), the Python one, or auto (jit where it applies).")
@click.option("--prefetch", type=click.IntRange(min=1), default=2, show_default=True,
              help="Requests the broker keeps outstanding at each planner process, so the "
                   "next one is already there when a search ends (1: one at a time).")
@click.option("--max-in-flight", type=click.IntRange(min=1), default=32, show_default=True,
              help="Requests one client may have queued or planned at once (beyond: 'busy').")
@click.option("--keys", "keys_dir", type=click.Path(file_okay=False), default=None,
              help="Key folder (pi-a3c keys generate): CURVE, only its clients/ accepted.")
@click.option("--insecure", is_flag=True,
              help="Allow binding beyond loopback without --keys (a warning is logged).")
def planner_command(bind: str, procs: int, rollouts: int, budget_ms: float | None,
                    depth: int | None, rollout_policy: str, engine: str,
                    prefetch: int, max_in_flight: int, keys_dir: str | None,
                    insecure: bool) -> None:
    """Serve MCTS plans over ZeroMQ from a pool of planner processes (Ctrl-C stops)."""
    from planner_service.mcts import MCTSConfig
    from planner_service.service import run_service

    changes = {"depth": depth} if depth is not None else {}
    try:
        defaults = MCTSConfig(rollouts=rollouts, budget_ms=budget_ms,
                              rollout_policy=rollout_policy, engine=engine, **changes)
        run_service(bind, procs, defaults, echo=click.echo, prefetch=prefetch,
                    keys=_load_keys(keys_dir, "server"), insecure=insecure,
                    max_in_flight=max_in_flight)
    except (ValueError, RuntimeError) as e:
        raise click.ClickException(str(e)) from None


def _option_of_field(f) -> click.Option:
    """The command-line option of one `TrainConfig` field: its name (``t_max`` ->
    ``--t-max``; ``timeout_s`` -> ``--timeout``, which takes a duration), type, default and
    docstring, so that the dataclass is the one source of every training setting."""
    from workers.config import CHOICES, field_docs

    kind = str(f.type)
    optional = "None" in kind
    base = kind.split("|")[0].strip()
    name = f.name[:-2] if f.name.endswith("_s") else f.name
    flag = "--" + name.replace("_", "-")
    help_text = field_docs().get(f.name, "")
    if base == "bool":
        return click.Option([f"{flag}/--no-{flag[2:]}", f.name], default=f.default,
                            show_default=True, help=help_text)
    if f.name.endswith("_s"):
        ptype: click.ParamType = _Seconds(off_ok=f.default == 0)
    elif f.name in CHOICES:
        ptype = click.Choice(CHOICES[f.name])
    else:
        ptype = {"int": click.INT, "float": click.FLOAT}.get(base, click.STRING)
    if optional and f.default is not None:
        ptype = _OrNone(ptype)  # e.g. --max-grad-norm none switches the clipping off
    return click.Option([flag, f.name], type=ptype, default=f.default,
                        show_default=f.default is not None, help=help_text)


def _config_options(scope: str):
    """Decorator: ``--config FILE`` and one option per `TrainConfig` field; ``scope`` is
    ``"train"`` (all of them) or ``"worker"`` (all but the server's and supervisor's)."""
    from dataclasses import fields

    from workers.config import SERVER_AND_RUN_FIELDS, TrainConfig

    def decorate(command):
        options = [click.Option(["--config", "config_file"],
                                type=click.Path(exists=True, dir_okay=False), default=None,
                                help="TOML (or YAML, with PyYAML) file of training options "
                                     "(TrainConfig field names, flat or under [train]); "
                                     "options given on the command line win.")]
        options += [_option_of_field(f) for f in fields(TrainConfig)
                    if scope == "train" or f.name not in SERVER_AND_RUN_FIELDS]
        flags = [flag for o in command.params + options for flag in o.opts + o.secondary_opts]
        clashes = sorted({flag for flag in flags if flags.count(flag) > 1})
        if clashes:  # e.g. a field x_s beside a field x: both would be --x
            raise RuntimeError(f"TrainConfig fields and {command.name}'s own options share "
                               f"the options {clashes}")
        command.params.extend(options)
        return command
    return decorate


def _train_config(ctx: click.Context, config_file: str | None):
    """TrainConfig from defaults, the --config file, then the options actually typed."""
    from dataclasses import fields

    from click.core import ParameterSource

    from workers.config import TrainConfig, build_config, read_config_file
    names = {f.name for f in fields(TrainConfig)}
    given = {k: v for k, v in ctx.params.items()
             if k in names and ctx.get_parameter_source(k) == ParameterSource.COMMANDLINE}
    try:
        return build_config(read_config_file(config_file) if config_file else {}, given)
    except (ValueError, OSError) as e:
        raise click.ClickException(str(e)) from None


@_config_options("worker")
@main.command("worker")
@click.option("--server", default="tcp://127.0.0.1:5555", show_default=True,
              type=_Endpoint(bind=False),
              help="The parameter server's endpoint (its --bind).")
@click.option("--role", type=click.Choice(["a3c", "demonstrator"]), default="a3c",
              show_default=True, help="a3c acts with the network; demonstrator acts with the "
              "MCTS planner and adds the planner-imitation loss.")
@click.option("--count", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes to start (each restarted when it dies).")
@click.option("--id", "worker_id", default=None,
              help="Worker id (with --count N, a prefix; default ROLE-HOST-PID).")
@click.pass_context
def worker_command(ctx: click.Context, server: str, role: str, count: int,
                   worker_id: str | None, config_file: str | None, **_: object) -> None:
    """Run A3C or demonstrator worker processes against a parameter server: play, compute
    gradients on a local network, push them, pull weights; reconnect with backoff."""
    import os
    import socket

    from workers.launch.supervisor import run_workers
    config = _train_config(ctx, config_file)
    _load_keys(config.keys, "client", config.key_name)  # a missing key fails here, once
    prefix = worker_id or f"{role}-{socket.gethostname()}-{os.getpid()}"
    try:
        code = run_workers(config, role, server, count, prefix, config.seed, echo=click.echo)
    except ValueError as e:
        raise click.ClickException(str(e)) from None
    raise SystemExit(code)


def _ray_defaults() -> tuple[float, float, float]:
    from workers.launch.ray_placement import (DEFAULT_PLACEMENT_TIMEOUT_S, DEFAULT_SERVER_CPUS,
                                       DEFAULT_WORKER_CPUS)
    return DEFAULT_SERVER_CPUS, DEFAULT_WORKER_CPUS, DEFAULT_PLACEMENT_TIMEOUT_S


_RAY_DEFAULTS = _ray_defaults()


@_config_options("train")
@main.command("train")
@click.option("--launcher", type=click.Choice(["local", "ray"]), default="local",
              show_default=True, help="local: processes on this machine; ray: Ray actors on "
              "a Ray cluster (pip install 'pi-a3c[ray]'), ZeroMQ still the data path.")
@click.option("--ray-address", default=None,
              help="With --launcher ray: the cluster (e.g. HEAD:6379 or auto; default: start "
                   "Ray on this machine).")
@click.option("--demonstrator-resource", default=None,
              help="With --launcher ray: place demonstrators only on nodes with this custom "
                   "resource (ray start --resources '{\"LABEL\": N}'), and A3C workers only "
                   "on nodes without it.")
@click.option("--server-cpus", type=click.FloatRange(min=0), default=None,
              help="With --launcher ray: the CPUs Ray reserves for the server actor, a "
                   f"fraction below 1 or a whole number [default: {_RAY_DEFAULTS[0]}].")
@click.option("--worker-cpus", type=click.FloatRange(min=0, min_open=True), default=None,
              help="With --launcher ray: the CPUs Ray reserves for each worker actor (A3C and "
                   f"demonstrator) [default: {_RAY_DEFAULTS[1]}: the server, 2 workers and "
                   f"1 demonstrator fit on 2 CPUs; 1 gives each its own core].")
@click.option("--placement-timeout", type=_Seconds(), default=None,
              help="With --launcher ray: how long every actor may wait for Ray to place it "
                   f"before the run stops and says what the cluster lacks [default: "
                   f"{_RAY_DEFAULTS[2]:g}s].")
@click.option("--allow-partial", is_flag=True, default=False,
              help="With --launcher ray: go on when some worker actors are not placed within "
                   "--placement-timeout (the progress lines count them as pending).")
@click.pass_context
def train_command(ctx: click.Context, config_file: str | None, launcher: str,
                  ray_address: str | None, demonstrator_resource: str | None,
                  server_cpus: float | None, worker_cpus: float | None,
                  placement_timeout: float | None, allow_partial: bool,
                  **_: object) -> None:
    """Train PI-A3C on this machine: start the parameter server and all workers as separate
    processes, supervise them, print progress (frames, episodes, A3C win rate, suicides,
    updates/s) and leave a run directory with config, metrics and checkpoints. With
    --launcher ray the same processes run as actors on a Ray cluster."""
    from workers.launch.supervisor import train
    config = _train_config(ctx, config_file)
    ray_only = {"--ray-address": ray_address, "--demonstrator-resource": demonstrator_resource,
                "--server-cpus": server_cpus, "--worker-cpus": worker_cpus,
                "--placement-timeout": placement_timeout,
                "--allow-partial": allow_partial or None}
    given = [name for name, value in ray_only.items() if value is not None]
    if launcher == "local" and given:
        raise click.UsageError(f"{', '.join(given)} need{'s' if len(given) == 1 else ''} "
                               f"--launcher ray")
    try:
        if launcher == "ray":
            from workers.launch.ray_launcher import RayOptions, train_on_ray
            chosen = {"address": ray_address, "demonstrator_resource": demonstrator_resource,
                      "server_cpus": server_cpus, "worker_cpus": worker_cpus,
                      "placement_timeout_s": placement_timeout}
            options = RayOptions(allow_partial=allow_partial,
                                 **{k: v for k, v in chosen.items() if v is not None})
            summary = train_on_ray(config, options, echo=click.echo)
        else:
            summary = train(config, echo=click.echo)
    except (RuntimeError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"run directory: {summary.run_dir}")


@main.command("eval")
@click.option("--checkpoint", required=True, type=click.Path(exists=True),
              help="Checkpoint file, checkpoints/ directory or run directory (latest).")
@click.option("--opponent", default="static", show_default=True,
              help="Opponent agent: static, rule-based, policy:RUN_DIR[:greedy|sample], ... "
                   "(any agent spec).")
@click.option("--games", type=click.IntRange(min=1), default=100, show_default=True,
              help="Games per policy (greedy and sampled).")
@click.option("--game", default="mini", show_default=True, help="Game config.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Seed of the games.")
@click.option("--layouts", type=click.Choice(["natural", "stratified"]), default="natural",
              show_default=True,
              help="Start layouts of the games: as the game draws them, or equal shares of "
                   "each (two-agent games that draw their corners).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
@_progress_option
def eval_command(checkpoint: str, opponent: str, games: int, game: str, seed: int,
                 layouts: str, as_json: bool, progress: bool) -> None:
    """Evaluate a checkpoint: win/tie/loss and suicide rates of the greedy and the sampled
    policy over N fresh games against the opponent."""
    import json

    from experiments.progress import Progress
    from workers.evaluate import MODES, evaluate_checkpoint, format_results
    if layouts == "stratified":
        # The evaluator plays a game that draws no corners in its one layout (what a run's
        # extra evaluation games rely on); asked for by hand, that would be a silent no.
        from env.board import draws_start_layouts
        from env.config import get_config

        try:
            drawn = draws_start_layouts(get_config(game))
        except (KeyError, ValueError) as e:
            raise click.ClickException(str(e)) from None
        if not drawn:
            raise click.ClickException(f"--layouts stratified needs a two-agent game that draws "
                                       f"its start corners (mini); {game} always starts in one "
                                       f"layout")
    try:
        with Progress(games * len(MODES), "games", enabled=progress) as bar:
            version, results = evaluate_checkpoint(checkpoint, game, opponent, games, seed,
                                                   on_game=bar.advance, layouts=layouts)
    except (ValueError, FileNotFoundError) as e:
        raise click.ClickException(str(e)) from None
    if as_json:
        click.echo(json.dumps({"version": version, "opponent": opponent, "game": game,
                               "results": [r.to_dict() for r in results]}, indent=2))
    else:
        click.echo(f"checkpoint version {version}, {games} games per policy vs {opponent} "
                   f"on {game}")
        click.echo(format_results(results))


@main.command("sb3")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Run directory to create (e.g. runs/cmp-sb3/sb3-ppo/seed-1, a variant of "
                   "an experiment directory).")
@click.option("--game", default="mini", show_default=True, help="Game config.")
@click.option("--opponent", default="static", show_default=True, help="Opponent agent spec.")
@click.option("--seed", type=click.IntRange(min=0), default=1, show_default=True,
              help="Seed of PPO, its envs and the evaluation games (as a run's seed).")
@click.option("--duration", type=_Seconds(), default="15m", show_default=True,
              help="Training time (evaluations do not count).")
@click.option("--eval-every", type=_Seconds(), default="2m", show_default=True,
              help="Training time between evaluations.")
@click.option("--eval-games", type=click.IntRange(min=1), default=30, show_default=True,
              help="Games per evaluation and acting mode (greedy, sampled).")
@click.option("--envs", type=click.IntRange(min=1), default=8, show_default=True,
              help="Games in SB3's vector env.")
@click.option("--vec", type=click.Choice(["dummy", "subproc"]), default="dummy",
              show_default=True, help="SB3's vector env: in process, or one process per env.")
@click.option("--threads", type=click.IntRange(min=1), default=None,
              help="Torch threads (default 1, as an A3C worker has).")
@click.option("--eval-layouts", type=click.Choice(["natural", "stratified"]),
              default="natural", show_default=True,
              help="Start layouts of the evaluation games: as the game draws them, or every "
                   "layout in equal shares (a run's eval_layouts).")
def sb3_command(out_dir: str, game: str, opponent: str, seed: int, duration: float,
                eval_every: float, eval_games: int, envs: int, vec: str,
                threads: int | None, eval_layouts: str) -> None:
    """Train stable-baselines3's PPO (the [sb3] extra) on the Gymnasium env for a wall-clock
    budget, evaluated as the project evaluates its runs (greedy and sampled, fresh games):
    eval.csv, metrics.csv, episodes.csv and FINISHED, which summarize and plot read."""
    try:
        from experiments.sb3_baseline import train_sb3
    except ImportError as e:
        raise click.ClickException(f"the sb3 baseline needs the [sb3] extra "
                                   f"(pip install -e '.[sb3]'): {e}") from None
    from workers.config import check_agent_spec
    try:
        check_agent_spec(opponent)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--opponent") from None
    try:
        done = train_sb3(out_dir, game, opponent, seed, duration, eval_every, eval_games,
                         envs, vec, threads=threads, eval_layouts=eval_layouts,
                         log=lambda line: click.echo(line, err=True))
    except ValueError as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"sb3 ppo: {done['frames']} frames, {done['updates']} updates in "
               f"{done['training_s']:.0f} s of training (+{done['eval_s']:.0f} s evaluating); "
               + ", ".join(f"{m} win {r['win_rate']:.0%} suicide {r['suicide_rate']:.0%}"
                           for m, r in done["final"].items()) + f"; {out_dir}")


def _csv_ints(text: str | None) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise click.BadParameter(f"not a comma-separated list of integers: {text!r}") from None


@main.command("experiment")
@click.argument("spec", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Experiment directory (default runs/<spec name>).")
@click.option("--resume", is_flag=True,
              help="Continue the experiment in --out (or start it if there is none): skip "
                   "finished runs, resume unfinished ones from their last checkpoint, with "
                   "the overrides it was started with unless others are given.")
@click.option("--processes", type=click.IntRange(min=1), default=None,
              help="A3C workers + demonstrators of every variant (overrides the spec).")
@click.option("--seeds", default=None, help="Comma-separated seeds (overrides the spec).")
@click.option("--duration", default=None, help="Training time per run (e.g. 20m; overrides "
              "the spec's [budget] duration).")
@click.option("--max-frames", type=click.IntRange(min=1), default=None,
              help="Env frames per run (overrides the spec's [budget] max_frames).")
@click.option("--eval-every", default=None, help="Evaluation period (e.g. 2m; 0: none).")
@click.option("--eval-games", type=click.IntRange(min=1), default=None,
              help="Games per evaluation and acting mode.")
@click.option("--variants", "only", default=None,
              help="Comma-separated variants to run (default: all of the spec).")
@click.option("--set", "settings", multiple=True, metavar="FIELD=VALUE",
              help="A TrainConfig field for every variant (repeatable; VALUE as in TOML).")
@click.option("--dry-run", is_flag=True, help="Print the runs and their configs, run nothing.")
@click.option("--verbose", is_flag=True, help="Also print every run's progress lines.")
@_progress_option
def experiment_command(spec: str, out_dir: str | None, resume: bool, processes: int | None,
                       seeds: str | None, duration: str | None, max_frames: int | None,
                       eval_every: str | None, eval_games: int | None, only: str | None,
                       settings: tuple[str, ...], dry_run: bool, verbose: bool,
                       progress: bool) -> None:
    """Run the variants x seeds of an experiment spec (TOML), one `train` run each, one
    after another, with one progress line per run; resumable (--resume)."""
    import json
    from pathlib import Path

    from experiments.runner import (SpecError, experiment_from_dir, load_spec, parse_value,
                                    run_experiment)
    parsed = {}
    for item in settings:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise click.BadParameter(f"--set wants FIELD=VALUE, got {item!r}")
        parsed[key.strip()] = parse_value(value.strip())
    seed_list = _csv_ints(seeds)
    if seed_list is not None and any(x < 0 for x in seed_list):
        raise click.BadParameter(f"seeds must be 0 or more, got {seeds!r}",
                                 param_hint="'--seeds'")
    given = dict(processes=processes, seeds=seed_list, duration=duration,
                 max_frames=max_frames, eval_every=eval_every, eval_games=eval_games,
                 only=tuple(v.strip() for v in only.split(",")) if only else None,
                 settings=parsed or None)
    out = Path(out_dir or Path("runs") / Path(spec).stem)
    stored = experiment_from_dir(out) if resume else None
    if stored and all(v is None for v in given.values()):
        o = stored.get("overrides", {})
        given = dict(processes=o.get("processes"),
                     seeds=tuple(o["seeds"]) if o.get("seeds") else None,
                     duration=o.get("duration"), max_frames=o.get("max_frames"),
                     eval_every=o.get("eval_every"), eval_games=o.get("eval_games"),
                     only=tuple(o["variants"]) if o.get("variants") else None,
                     settings=o.get("set"))
    try:
        experiment = load_spec(spec, **given)
        if dry_run:
            from workers.config import TrainConfig
            defaults = TrainConfig().to_dict()
            for plan in experiment.runs(out):
                changed = {k: v for k, v in plan.config.to_dict().items()
                           if k != "run_dir" and v != defaults[k]}
                click.echo(f"{plan.name}: {json.dumps(changed, sort_keys=True)}")
            return
        outcomes = run_experiment(experiment, out, resume=resume, echo=click.echo,
                                  verbose=verbose, progress=progress)
    except SpecError as e:
        raise click.ClickException(str(e)) from None
    if any(o.status == "stopped" for o in outcomes):
        raise SystemExit(130)
    if any(o.status == "failed" for o in outcomes):
        raise SystemExit(1)


@main.command("plot")
@click.argument("experiment_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--metric", type=click.Choice(["win", "reward", "suicide", "tie", "win-adjacent",
                                            "win-anti-diagonal", "win-main-diagonal"]),
              default="win", show_default=True,
              help="What the curves show (win-<layout>: the evaluation games that started in "
                   "that layout; evaluation panels only).")
@click.option("--x", "x_axis", type=click.Choice(["time", "frames", "learner-frames"]),
              default="time", show_default=True,
              help="Training time, env frames of all workers, or the A3C workers' frames.")
@click.option("--window", type=click.IntRange(min=1), default=100, show_default=True,
              help="Training episodes in the moving average.")
@click.option("--game", default=None,
              help="The evaluation rows of another game the runs were also evaluated on "
                   "(e.g. OneVsOne-v0, [eval] also); default: the training game.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True,
              help="Image file to write (PNG, SVG or PDF by its suffix).")
def plot_command(experiment_dir: str, metric: str, x_axis: str, window: int,
                 game: str | None, out_path: str) -> None:
    """Learning curves of an experiment: mean over seeds and one standard deviation per
    variant, for training episodes and for the greedy and sampled evaluations (needs the
    [plot] extra: pip install -e '.[plot]')."""
    try:
        from experiments.plots import save_plot
        import matplotlib  # noqa: F401
    except ImportError:
        raise click.ClickException("plotting needs matplotlib: pip install -e '.[plot]'"
                                   ) from None
    try:
        save_plot(experiment_dir, out_path, metric, x_axis, window, game=game)
    except (FileNotFoundError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"wrote {out_path}")


@main.command("summarize")
@click.argument("experiment_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of tables.")
def summarize_command(experiment_dir: str, as_json: bool) -> None:
    """Per variant, mean and std over seeds of the final and best evaluation win rates,
    suicide rates, frames and updates, and the time and frames to 20/50/80% win rate."""
    import json

    from experiments.summary import format_summary, summarize
    try:
        summary = summarize(experiment_dir)
    except (FileNotFoundError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))


@main.command("archive")
@click.argument("experiment_dir", type=click.Path(exists=True, file_okay=False))
@click.argument("dest", type=click.Path(file_okay=False))
@click.option("--unfinished", is_flag=True, help="Archive unfinished runs too.")
def archive_command(experiment_dir: str, dest: str, unfinished: bool) -> None:
    """Copy an experiment's records (eval, metrics and episode CSVs, gzipped; configs and
    logs; no checkpoints) into DEST, beside runs archived there before, so that `summarize`
    and `plot` can read them after the machine that ran them is gone."""
    from experiments.archive import archive_experiment
    try:
        done = archive_experiment(experiment_dir, dest, unfinished=unfinished)
    except (FileNotFoundError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    for name in done.runs:
        click.echo(f"archived {name}")
    for name in done.skipped:
        click.echo(f"skipped {name} (unfinished; --unfinished archives it)")
    click.echo(f"{len(done.runs)} runs, {done.bytes_in / 1e6:.1f} MB of records in "
               f"{done.bytes_out / 1e6:.1f} MB: {dest}")


# -- commands end --

if __name__ == "__main__":
    main()
