"""The ``telemed`` console script.

Services and tools register a Typer app under the ``telemed.commands`` entry-point group
(see ``pyproject.toml``); this module finds them, so ``shared`` never imports a service.
Errors reach the user as one line on standard error and a non-zero exit status.
"""

from __future__ import annotations

import os
import sys
from importlib.metadata import entry_points

import typer

from shared.errors import TelemedError

app = typer.Typer(
    name="telemed",
    help="Telemedicine robot platform.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


def _register() -> None:
    for ep in sorted(entry_points(group="telemed.commands"), key=lambda e: e.name):
        sub = ep.load()
        app.add_typer(sub, name=ep.name)


def main(argv: list[str] | None = None) -> None:
    """Run the CLI; map every known failure to a one-line message on stderr."""
    _register()
    try:
        app(args=argv, standalone_mode=True)
    except TelemedError as exc:
        print(f"telemed: error: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        sys.exit(130)
    except Exception as exc:  # a bug, not bad input: still one line unless debugging
        if os.environ.get("TELEMED_DEBUG"):
            raise
        print(
            f"telemed: internal error: {type(exc).__name__}: {exc} "
            "(set TELEMED_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        sys.exit(70)
