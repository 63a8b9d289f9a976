"""``python -m robot_client``."""

from robot_client.cli import app

app(prog_name="robot_client")
