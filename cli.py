"""The ``pi-a3c`` command line: builds configs and starts things; the logic lives in the packages."""
from __future__ import annotations

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="pi-a3c")
def main() -> None:
    """PI-A3C: A3C with shallow-MCTS demonstrators on a fast Pommerman simulator."""


# Each command below is a thin wrapper: parse options, call into env/, planner_service/,
# workers/ or parameter_server/, print. Keep one command per block.

# -- commands end --

if __name__ == "__main__":
    main()
