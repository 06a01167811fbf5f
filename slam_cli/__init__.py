"""The ``slam`` console script: the core's commands and the service client's in one parser.

It sits above both ``slam_core`` (which must not import the service) and ``service``, so
neither imports the other's command line; ``python -m slam_cli`` is the same command,
``python -m slam_core`` the core's commands alone.
"""

from __future__ import annotations

from service.client_cli import add_client_commands
from slam_core import cli


def main(argv: list[str] | None = None) -> int:
    return cli.main(argv, extra_commands=(add_client_commands,))
