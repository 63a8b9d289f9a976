"""``python -m physician_client`` is ``telemed physician``."""

from physician_client.cli import main

main()
