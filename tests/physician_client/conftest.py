"""The file server with a stored visit (the records API tests' fixtures), for the client."""

from tests.file_server.test_records_api import coded, server

__all__ = ["coded", "server"]
