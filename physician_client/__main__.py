"""``python -m physician_client``."""

from shared.placeholder import not_yet

not_yet("physician client", "live and previous-visit views")
