"""The layering the architecture describes (docs/architecture.md), checked on the source.

Each room of the tree may import only the rooms below it:

    cli.py
    experiments/            studies over many runs
    workers/launch/         starting and watching a run's processes
    workers/                the learning math and the worker processes
    planner_service/        the planner, its service   parameter_server/   the server
    transport/              ZeroMQ plumbing            env/                the game

and inside the game, the pure core (``env/*.py``: rules, state, boards, observations,
features) sits below the compiled twin, which sits below the agents (``rule-based`` is the
compiled rule-based agent, built on `env.compiled.rule_based`), and these below replays and,
on top, the adapters. Every import counts, a lazy one inside a function too, and the module
graph has no circle. The pure game imports without numba."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("env", "planner_service", "parameter_server", "transport", "workers", "experiments")

# Rooms, each a module-name prefix; a module belongs to the longest prefix that names it.
# The pure game's room is "env" itself (its top-level modules), its studies built on
# agents and replays (play, analysis, endings) are rooms of their own.
MAY_IMPORT: dict[str, set[str]] = {
    "transport": set(),
    "env": set(),
    "env.agents": {"env", "env.compiled"},
    "env.compiled": {"env"},
    "env.replays": {"env", "env.agents"},
    "env.play": {"env", "env.agents", "env.replays"},
    "env.analysis": {"env", "env.agents"},
    "env.endings": {"env", "env.replays"},
    "env.adapters": {"env", "env.agents", "env.compiled", "env.replays"},
    "planner_service": {"env", "env.agents", "env.compiled", "transport"},
    "parameter_server": {"transport"},
    "workers": {"env", "env.agents", "env.compiled", "planner_service", "parameter_server",
                "transport"},
    "workers.launch": {"env", "env.agents", "env.compiled", "planner_service",
                       "parameter_server", "transport", "workers"},
    # The stable-baselines3 baseline (experiments/sb3_baseline.py) trains on the Gymnasium
    # adapter, the top of the game and still below every study.
    "experiments": {"env", "env.agents", "env.compiled", "env.replays", "env.play",
                    "env.analysis", "env.endings", "env.adapters", "planner_service", "parameter_server",
                    "transport", "workers", "workers.launch"},
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path) -> set[str]:
    """The project modules a source file imports anywhere (lazy imports too), as dotted
    names: ``from a.b import c`` counts as ``a.b`` and, where ``a.b.c`` is a module, as that."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            targets = [source] + [f"{source}.{alias.name}" for alias in node.names]
        else:
            continue
        out |= {t for t in targets if t.split(".")[0] in PACKAGES and is_module(t)}
    return out


def is_module(name: str) -> bool:
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").exists() or (path / "__init__.py").exists()


def room_of(name: str) -> str:
    rooms = [r for r in MAY_IMPORT if name == r or name.startswith(r + ".")]
    return max(rooms, key=len)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for package in PACKAGES for p in (ROOT / package).rglob("*.py")}


@pytest.mark.parametrize("room", sorted(MAY_IMPORT))
def test_a_room_imports_only_the_rooms_below_it(room):
    offenders = {}
    for name, path in project_modules().items():
        if room_of(name) != room:
            continue
        bad = sorted(t for t in imports_of(path)
                     if room_of(t) != room and room_of(t) not in MAY_IMPORT[room])
        if bad:
            offenders[name] = bad
    assert offenders == {}


def test_the_module_graph_has_no_circle():
    modules = project_modules()
    graph = {name: {t for t in imports_of(path) if t in modules and t != name}
             for name, path in modules.items()}
    # A package's __init__ is imported with each of its submodules, so importing one's own
    # package from inside it is no arrow of its own (Python has loaded it already).
    for name in graph:
        graph[name] = {t for t in graph[name] if not name.startswith(t + ".")}
    state: dict[str, int] = {}
    circles: list[list[str]] = []

    def visit(node: str, trail: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                circles.append(trail[trail.index(nxt):] + [nxt] if nxt in trail
                               else [node, nxt])
            elif nxt not in state:
                visit(nxt, trail + [nxt])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert circles == []


def test_a_folder_holds_a_dozen_modules_at_most():
    crowded = {}
    for package in PACKAGES:
        for folder in [ROOT / package, *(p.parent for p in (ROOT / package).rglob("*/__init__.py"))]:
            modules = [p for p in folder.glob("*.py") if p.name != "__init__.py"]
            if len(modules) > 12:
                crowded[str(folder.relative_to(ROOT))] = len(modules)
    assert crowded == {}


def test_the_pure_game_imports_without_numba_or_the_compiled_twin():
    code = ("import sys, env; env.step(env.new_game('mini', 0), [0, 0]); "
            "print(sorted(m for m in sys.modules if m == 'numba' or m.startswith('env.compiled')"
            " or m.startswith('torch')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_importing_a_compiled_module_prunes_no_cache_and_sets_no_environment():
    # Entry points do both, once (workers.launch.processes.prepare_process); an import must
    # leave the tree and the environment as they were.
    code = ("import os; before = dict(os.environ); "
            "import env.compiled.kernel, env.compiled.kernel_obs, planner_service.jit_search, "
            "workers.model; "
            "print(sorted(set(os.environ.items()) ^ set(before.items())))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
    sources = [ROOT / "env" / "compiled" / "kernel.py", ROOT / "planner_service" / "jit_search.py"]
    for source in sources:
        text = source.read_text()
        tree = ast.parse(text)
        calls = [n for n in tree.body if isinstance(n, ast.Expr) and isinstance(n.value, ast.Call)]
        assert calls == [], f"{source.name} calls something at import"
