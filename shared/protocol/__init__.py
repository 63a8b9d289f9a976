"""Sans-IO wire formats and state machines of the media transport.

Bytes and clock readings in, bytes and events out: no sockets, no asyncio (those live in
:mod:`shared.net`). Every parser raises :class:`MalformedPacket` with a short ``reason``
slug that the sessions count, never anything else.
"""
