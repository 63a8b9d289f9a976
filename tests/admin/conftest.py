from __future__ import annotations

import httpx
import pytest

from admin.config import AdminSettings
from tests.admin.world import World, build_world


@pytest.fixture
async def world(client: httpx.AsyncClient, settings: AdminSettings) -> World:
    return await build_world(client, settings)
