"""The file server's HTTP routes."""
