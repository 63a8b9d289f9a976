"""Records bodies and their rules shared by the services."""
