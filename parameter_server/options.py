"""Command options from a TOML or YAML file, for ``pi-a3c server --options FILE``.

The file is a flat table of option names (``bind``, ``stats-bind`` or ``stats_bind``, ...) or
the same under a ``[server]`` table; values given on the command line win over the file's.
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any


def load_options(path: str | Path, section: str = "server") -> dict[str, Any]:
    """The options in ``path`` (``.toml``; ``.yaml``/``.yml`` when PyYAML is installed), with
    names normalised to Python identifiers (``stats-bind`` -> ``stats_bind``)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".toml":
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    elif suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ValueError(f"{path}: YAML needs PyYAML, which is not installed; use TOML"
                             ) from None
        with path.open() as fh:
            data = yaml.safe_load(fh) or {}
    else:
        raise ValueError(f"{path}: option files must end in .toml, .yaml or .yml")
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a table of options")
    if isinstance(data.get(section), dict):
        data = data[section]
    return {str(k).replace("-", "_"): v for k, v in data.items()}
