"""``python -m shared.cli_entry ARGS`` runs the ``telemed`` console script (for subprocesses)."""

from shared.cli import main

if __name__ == "__main__":
    main()
