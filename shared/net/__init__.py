"""The asyncio shells of the media transport: UDP endpoints and the network emulator."""
