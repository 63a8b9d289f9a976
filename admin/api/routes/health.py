"""Liveness and readiness (public, no patient data)."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel
from sqlalchemy import text

from shared.api.deps import DbDep

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str
    database: str


@router.get("/health", response_model=Health)
async def health(db: DbDep) -> Health:
    """``ok`` when the service answers and its database does."""
    await db.execute(text("SELECT 1"))
    return Health(status="ok", database=db.get_bind().dialect.name)
