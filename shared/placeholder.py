"""Entry point of a service whose issue has not landed yet: say so in one line, exit 2."""

from __future__ import annotations

import sys


def not_yet(service: str, capability: str) -> None:
    print(
        f"telemed: error: the {service} is not built yet ({capability}); "
        "only `telemed admin` and `telemed demo` run today",
        file=sys.stderr,
    )
    sys.exit(2)
