"""``python -m admin`` is ``telemed admin``."""

from admin.cli import main

main()
