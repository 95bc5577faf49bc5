"""Agents written for the public playground, as players here:
``make_agent("playground:package.module.Class")``.

A playground agent is a class built with no arguments that has ``act(obs, action_space) ->
action``, and optionally ``init_agent(id, game_type)`` (called once, before its first game)
and ``episode_end(reward)`` (after every game) and ``shutdown()`` (when its env is closed).
`PlaygroundAgent` wraps one:

* the observation is `env.observe.observe`'s dict, which already has the playground's keys,
  types and shapes field by field (docs/agents.md has the table); when the playground's own
  package (``pommerman``) is importable, ``teammate``/``enemies`` become its ``Item``
  members and ``init_agent`` gets its ``GameType``, so comparisons such as
  ``obs["teammate"] == constants.Item.AgentDummy`` hold; otherwise they are this package's
  `Item`/`GameType` (same names and values, ``.value`` and ``.name`` work alike);
* ``action_space`` is `DiscreteActions`, the six actions with ``n``, ``sample()`` (drawn from
  the wrapper's seeded generator, so an agent that samples from it replays exactly) and
  ``contains()``, like the playground's ``gym.spaces.Discrete(6)``;
* the answer may be an int, a numpy integer or an enum member with an int ``value``.

The playground builds an agent once per match and calls ``init_agent`` once; our game
drivers call `Agent.init_agent` before every game. The wrapper therefore passes it on only
the first time, and builds a fresh instance when a later game gives it another id or game
type (a playground agent cannot change seats).
"""
from __future__ import annotations

import contextlib
import importlib
import numbers
import random
import sys
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from ..config import GameConfig
from ..constants import NUM_ACTIONS, GameType, Item
from .base import Agent


GLOBAL_KEY = 0x61AB
"""Spawn key of the stream that seeds the global generators per game."""


class DiscreteActions:
    """The six actions as the playground's ``action_space`` (``Discrete(6)``)."""

    n = NUM_ACTIONS
    shape: tuple[int, ...] = ()
    dtype = np.dtype(np.int64)

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng

    def sample(self) -> int:
        return int(self._rng.integers(NUM_ACTIONS))

    def contains(self, x: Any) -> bool:
        return isinstance(x, numbers.Integral) and not isinstance(x, bool) and 0 <= x < self.n

    def __contains__(self, x: Any) -> bool:
        return self.contains(x)

    def __repr__(self) -> str:
        return "Discrete(6)"


PLAYGROUND_INSTALL = ("pip install -e '.[playground]' and then the playground from its "
                      "repository: pip install --no-deps "
                      "git+https://github.com/MultiAgentLearning/playground (docs/agents.md)")
# What the playground needs on Python 3.11 that its own pins do not give (the [playground]
# extra installs them): module, distribution, whether the installed version will do, and
# what to install.
_PLAYGROUND_NEEDS = (
    ("gym", "gym", lambda v: v == "0.10.5", "gym==0.10.5"),
    ("pkg_resources", "setuptools", lambda v: int(v.split(".")[0]) < 81, "setuptools<81"),
    ("pyglet", "pyglet", lambda v: int(v.split(".")[0]) < 2, "pyglet<2"),
)


def playground_problems() -> list[str]:
    """What keeps the public playground (``pommerman``) from importing here, one phrase
    each; empty when nothing is known to be missing."""
    from importlib import metadata, util

    problems = []
    if util.find_spec("pommerman") is None:
        problems.append("the playground (package pommerman) is not installed")
    for module, dist, fits, want in _PLAYGROUND_NEEDS:
        try:
            version = metadata.version(dist)
        except metadata.PackageNotFoundError:
            problems.append(f"{want} is missing")
            continue
        try:
            ok = fits(version) and util.find_spec(module) is not None
        except ValueError:  # an odd version string: let the import decide
            ok = True
        if not ok:
            problems.append(f"{dist} {version} is installed; the playground needs {want}")
    return problems


def _playground_failed(exc: BaseException) -> bool:
    """Whether an import failed for want of the playground or of what it needs: a missing
    module of those names, or an error raised inside the playground's own files (pyglet 2
    fails there with an AttributeError)."""
    missing = str(getattr(exc, "name", None) or "").split(".")[0]
    if missing in ("pommerman", "gym", "pkg_resources", "pyglet"):
        return True
    frames = traceback.extract_tb(exc.__traceback__)
    return any("pommerman" in Path(f.filename).parts for f in frames)


@contextlib.contextmanager
def _quiet_stdout():
    # The playground prints to stdout when imported ("Import error NSDE! ..." without a
    # display), which would corrupt machine-read output (`pi-a3c play --json`): anything a
    # module prints while it is imported goes to stderr instead.
    with contextlib.redirect_stdout(sys.stderr):
        yield


def load_class(path: str) -> type:
    """The class named ``package.module.Class`` (refused with a clear message otherwise;
    when the import fails for want of the playground, the message says what is missing)."""
    module_name, _, class_name = path.rpartition(".")
    if not module_name or not class_name:
        raise ValueError(f"playground agent {path!r}: expected package.module.Class")
    try:
        with _quiet_stdout():
            module = importlib.import_module(module_name)
    except Exception as e:  # noqa: BLE001 (an import runs arbitrary code; name it, don't crash)
        about_playground = module_name.split(".")[0] == "pommerman" or _playground_failed(e)
        problems = playground_problems() if about_playground else []
        hint = (f"; {', '.join(problems)}: install with {PLAYGROUND_INSTALL}"
                if problems else "")
        raise ValueError(f"playground agent {path!r}: cannot import {module_name!r} "
                         f"({type(e).__name__}: {e}){hint}") from None
    cls = getattr(module, class_name, None)
    if not isinstance(cls, type):
        raise ValueError(f"playground agent {path!r}: {module_name} has no class "
                         f"{class_name!r}")
    if not callable(getattr(cls, "act", None)):
        raise ValueError(f"playground agent {path!r}: {class_name} has no act(obs, "
                         f"action_space) method")
    return cls


def _playground_constants() -> Any | None:
    # The playground's own enums, when its package is installed next to ours (and imports:
    # a broken install is left to `load_class`'s message if the agent's module needs it).
    try:
        with _quiet_stdout():
            return importlib.import_module("pommerman.constants")
    except Exception:  # noqa: BLE001
        return None


def _to_action(answer: Any, who: str) -> int:
    value = getattr(answer, "value", answer)  # an Action enum member
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        if isinstance(answer, (list, tuple)):
            raise ValueError(f"{who} answered {answer!r}: radio messages (TeamRadio) are not "
                             f"supported; answer one action")
        raise ValueError(f"{who} answered {answer!r}, not an action in 0..5")
    return int(value)


class PlaygroundAgent(Agent):
    """A playground-style agent class as an `Agent` (see the module docstring)."""

    name = "playground"

    def __init__(self, cls: type, seed: int | None = None, spec: str = "") -> None:
        super().__init__(seed)
        self.cls = cls
        self.spec = spec or f"{cls.__module__}.{cls.__qualname__}"
        self.action_space = DiscreteActions(self.rng)
        # Playground agents draw from Python's and numpy's global generators; a seeded
        # wrapper seeds both at every game (`reset`), from a stream of its own.
        self._global_seeds = (None if seed is None else
                              np.random.default_rng(np.random.SeedSequence([seed, GLOBAL_KEY])))
        self.inner: Any = self._build()
        self._seat: tuple[int, int] | None = None
        self._constants = _playground_constants()

    def _build(self) -> Any:
        try:
            return self.cls()
        except TypeError as e:
            raise ValueError(f"playground agent {self.spec}: cannot build it with no "
                             f"arguments ({e})") from None

    def _enum(self, name: str, member: Any) -> Any:
        if self._constants is None:
            return member
        return getattr(self._constants, name)(int(member))

    def init_agent(self, agent_id: int, config: GameConfig) -> None:
        super().init_agent(agent_id, config)
        seat = (agent_id, int(config.game_type))
        if self._seat == seat:
            return
        if self._seat is not None:
            self.shutdown()  # the old instance is done: it cannot change seats
            self.inner = self._build()
        if callable(getattr(self.inner, "init_agent", None)):
            self.inner.init_agent(agent_id, self._enum("GameType", GameType(config.game_type)))
        self._seat = seat

    def reset(self) -> None:
        """Seed ``random`` and ``numpy.random`` for this game (seeded wrappers only), so a
        playground agent that uses them plays the same game again from the same seeds, in
        one process or several."""
        if self._global_seeds is not None:
            value = int(self._global_seeds.integers(2**32))
            random.seed(value)
            np.random.seed(value)

    def act(self, observation: dict[str, Any], state=None) -> int:
        obs = observation
        if self._constants is not None:
            obs = dict(observation)
            obs["teammate"] = self._enum("Item", Item(observation["teammate"]))
            obs["enemies"] = [self._enum("Item", Item(e)) for e in observation["enemies"]]
        return _to_action(self.inner.act(obs, self.action_space),
                          f"playground agent {self.spec}")

    def episode_end(self, reward: int) -> None:
        if callable(getattr(self.inner, "episode_end", None)):
            self.inner.episode_end(reward)

    def shutdown(self) -> None:
        if callable(getattr(self.inner, "shutdown", None)):
            self.inner.shutdown()

    def __repr__(self) -> str:
        return f"PlaygroundAgent({self.spec}, seed={self._seed})"


def playground_factory(argument: str | None, seed: int | None) -> PlaygroundAgent:
    """Factory registered as ``playground``: the argument is ``package.module.Class``."""
    if not argument:
        raise ValueError("agent 'playground' needs a class: playground:package.module.Class")
    return PlaygroundAgent(load_class(argument), seed, argument)


__all__ = ["DiscreteActions", "PLAYGROUND_INSTALL", "PlaygroundAgent", "load_class",
           "playground_factory", "playground_problems"]
