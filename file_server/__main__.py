"""``python -m file_server``."""

from shared.placeholder import not_yet

not_yet("file server", "transport and storage issues")
