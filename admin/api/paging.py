"""Pagination of listings: ``limit`` / ``offset`` in, :class:`~admin.schemas.Page` out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

from fastapi import Depends, Query
from sqlalchemy import Select, func, select
from sqlalchemy.ext.asyncio import AsyncSession

from admin.schemas import Page

T = TypeVar("T")

MAX_LIMIT = 200


@dataclass(frozen=True)
class PageParams:
    limit: int
    offset: int

    def wrap(self, items: list[T], total: int) -> Page[T]:
        """The response page holding ``items`` (already converted) of ``total``."""
        return Page[T](items=items, total=total, limit=self.limit, offset=self.offset)


def _page_params(
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT, description="page size")] = 50,
    offset: Annotated[int, Query(ge=0, le=1_000_000, description="records to skip")] = 0,
) -> PageParams:
    return PageParams(limit, offset)


PageDep = Annotated[PageParams, Depends(_page_params)]


async def fetch_page(
    db: AsyncSession, query: Select[Any], page: PageParams
) -> tuple[list[Any], int]:
    """Run ``query`` (filtered, ordered, one entity) for one page; return rows and total.

    The total rides along as ``count(*) OVER ()`` in the same statement; only a page past
    the end needs a second query to count.
    """
    windowed = query.add_columns(func.count().over().label("_total"))
    result = (await db.execute(windowed.limit(page.limit).offset(page.offset))).all()
    if result:
        return [row[0] for row in result], int(result[0][-1])
    if page.offset == 0:
        return [], 0
    total = await db.scalar(select(func.count()).select_from(query.order_by(None).subquery()))
    return [], int(total or 0)
