"""``python -m file_server``."""

from file_server.cli import app

app(prog_name="file_server")
