"""``telemed physician view``: serve the viewer on 127.0.0.1 and open it in the browser.

The socket is bound first (port 0: a free one), so the printed URL names the real port and
the guard knows the only ``Host`` to accept. The URL carries a fresh one-time token
(:mod:`.guard`); it is printed as one line ``viewer: URL`` (flushed) once the server
accepts connections, then handed to the browser (:mod:`webbrowser`) unless
``open_browser`` is false. Uvicorn runs without an access log (its lines would carry
patient and visit ids); Ctrl-C or SIGTERM stop it cleanly.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import socket
import sys
import webbrowser
from typing import Any

import uvicorn

from physician_client.hospitals import Hospitals
from physician_client.session import SessionStore
from physician_client.viewer.app import create_app
from shared.errors import ConfigurationError

log = logging.getLogger(__name__)

#: The only address the viewer listens on.
HOST = "127.0.0.1"


def bind(port: int) -> socket.socket:
    """A listening TCP socket on 127.0.0.1:``port`` (0: a free port).

    Raises
    ------
    ConfigurationError
        The port is taken or not ours to use.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.bind((HOST, port))
        sock.listen(128)
    except OSError as exc:
        sock.close()
        raise ConfigurationError(f"cannot listen on {HOST}:{port}: {exc.strerror or exc}") from exc
    sock.setblocking(False)
    return sock


def viewer_url(port: int, token: str) -> str:
    """The URL that opens the viewer (the token is spent at first use)."""
    return f"http://{HOST}:{port}/?token={token}"


async def _run(server: uvicorn.Server, sock: socket.socket, url: str, open_browser: bool) -> None:
    task = asyncio.create_task(server.serve(sockets=[sock]))
    while not server.started:
        if task.done():
            await task  # raises why it did not start
            raise ConfigurationError("the viewer stopped before it started")
        await asyncio.sleep(0.05)
    print(f"viewer: {url}", flush=True)
    if open_browser:
        opened = await asyncio.to_thread(webbrowser.open, url)
        if not opened:
            print("telemed physician: no browser could be opened: open the URL above",
                  file=sys.stderr, flush=True)  # fmt: skip
    await task


def serve(
    store: SessionStore | None,
    *,
    first_hospital: str | None = None,
    port: int = 0,
    open_browser: bool = True,
    timeout_s: float = 60.0,
    hospitals: Hospitals | None = None,
    offline: dict[str, Any] | None = None,
) -> None:
    """Serve the viewer until interrupted.

    Parameters
    ----------
    store : SessionStore
        The saved sign-ins the viewer uses.
    first_hospital : str, optional
        The hospital asked when a request names none.
    port : int, optional
        Port on 127.0.0.1 (0: a free one).
    open_browser : bool, optional
        Open the URL in the default browser.
    timeout_s : float, optional
        Per-request timeout towards the hospitals.
    hospitals : Hospitals, optional
        What the viewer shows instead of ``store``'s sign-ins (``telemed physician open``:
        :class:`~.offline.OfflineHospitals`).
    offline : dict, optional
        The download shown offline, told to the page.
    """
    if hospitals is None:
        if store is None:
            raise ConfigurationError("the viewer needs the sign-ins or a download to show")
        hospitals = Hospitals(store, timeout_s=timeout_s)
    sock = bind(port)
    actual = int(sock.getsockname()[1])
    token = secrets.token_urlsafe(32)
    app = create_app(hospitals, port=actual, token=token, first_hospital=first_hospital,
                     offline=offline)  # fmt: skip
    config = uvicorn.Config(
        app, host=HOST, port=actual, log_level="warning", access_log=False, lifespan="on",
        ws="none", server_header=False, proxy_headers=False,
    )  # fmt: skip
    server = uvicorn.Server(config)
    try:
        asyncio.run(_run(server, sock, viewer_url(actual, token), open_browser))
    finally:
        sock.close()
