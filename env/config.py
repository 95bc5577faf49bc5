"""Frozen game configurations, looked up by name."""
from __future__ import annotations

from dataclasses import dataclass

from .constants import AGENT_VIEW_SIZE, MAX_STEPS, GameType


@dataclass(frozen=True)
class GameConfig:
    """One Pommerman variant. Nothing mutates it; a `State` keeps a reference."""

    name: str
    """Registry name, e.g. ``"mini"``."""
    board_size: int
    """Side of the square board."""
    num_rigid: int
    """Rigid walls laid (even: they come in mirror pairs)."""
    num_wood: int
    """Wooden walls laid (even), wood lanes included."""
    num_items: int
    """Power-ups hidden under wood."""
    num_agents: int
    """2 or 4."""
    game_type: GameType
    """Decides done, rewards and info (FFA, Team, OneVsOne)."""
    max_steps: int = MAX_STEPS
    """The game is over once ``step_count`` reaches this."""
    view_size: int | None = None
    """Partial observability: agents see a (2v+1)^2 window; ``None`` means full view."""
    random_corners: bool = False
    """Mini-Pommerman: the agents start at distinct corners drawn each episode."""

    @property
    def blast_cap(self) -> int:
        """Blast strength cap: ``agent_view_size or 10`` in the reference (4 in team games)."""
        return self.view_size or 10

    @property
    def partially_observable(self) -> bool:
        return self.view_size is not None

    @property
    def teams(self) -> tuple[tuple[int, ...], ...]:
        if self.game_type == GameType.Team:
            return ((0, 2), (1, 3))
        return tuple((i,) for i in range(self.num_agents))

    def team_of(self, agent_id: int) -> tuple[int, ...]:
        """The team ``agent_id`` plays in (itself alone outside team games)."""
        for team in self.teams:
            if agent_id in team:
                return team
        raise ValueError(f"agent {agent_id} is not in a {self.name} game "
                         f"({self.num_agents} agents)")


CONFIGS: dict[str, GameConfig] = {}


def _register(cfg: GameConfig, *aliases: str) -> None:
    for name in (cfg.name, *aliases):
        CONFIGS[name] = cfg


_register(GameConfig("OneVsOne-v0", 8, 16, 16, 10, 2, GameType.OneVsOne), "onevsone", "1v1")
_register(
    GameConfig("mini", 8, 16, 16, 10, 2, GameType.OneVsOne, random_corners=True),
    "Mini-Pommerman",
)
_register(GameConfig("ffa", 11, 36, 36, 20, 4, GameType.FFA), "PommeFFACompetition-v0")
_register(
    GameConfig("team", 11, 36, 36, 20, 4, GameType.Team, view_size=AGENT_VIEW_SIZE),
    "PommeTeamCompetition-v0",
)


def get_config(config: str | GameConfig) -> GameConfig:
    """Return the config registered under ``config`` (or ``config`` itself)."""
    if isinstance(config, GameConfig):
        return config
    try:
        return CONFIGS[config]
    except KeyError:
        names = ", ".join(sorted({c.name for c in CONFIGS.values()}))
        raise ValueError(f"unknown game config {config!r}; known: {names}") from None
