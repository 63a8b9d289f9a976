"""The physician's viewer: a local page on 127.0.0.1, served by ``telemed physician view``.

- :mod:`.serve` binds the port, prints ``viewer: URL`` (a one-time token in it) and opens
  the browser;
- :mod:`.guard` lets only that browser tab in (token -> HttpOnly SameSite=Strict cookie,
  ``Host`` and origin checks, a strict Content-Security-Policy);
- :mod:`.app` relays the hospitals' records, frames and robot requests to the page with the
  physician's saved sign-ins (no token reaches the browser) and hands WebRTC offers of live
  visits to :class:`physician_client.live.LiveBridge`;
- :mod:`.media` keeps fetched frames in memory only (nothing is written to disk);
- :mod:`.registration` aligns the previous visit's frame on the current one (ROI centroids,
  laser-distance scale, ECC refinement on the skin);
- ``static/`` holds the page: plain HTML, CSS and JavaScript, nothing loaded from elsewhere.
"""
