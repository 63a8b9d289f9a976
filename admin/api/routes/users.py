"""Staff accounts: create, read, update, deactivate (admins only)."""

from __future__ import annotations

import uuid
from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import or_, select
from sqlalchemy.exc import IntegrityError

from admin import signin
from admin.api.deps import CtxDep
from admin.api.paging import PageDep, fetch_page
from admin.schemas import Page, UserCreate, UserPublic, UserUpdate
from shared.api.deps import AdminDep, AuditDep, DbDep
from shared.api.problems import problem_responses
from shared.db import Role, User
from shared.db.audit import AuditAction
from shared.errors import ConflictError, NotFoundError, RuleViolation

router = APIRouter(prefix="/users", tags=["users"], responses=problem_responses(400, 401, 403, 422))


@router.post("", status_code=201, response_model=UserPublic, responses=problem_responses(409))
async def create_user(
    body: UserCreate, db: DbDep, ctx: CtxDep, _: AdminDep, audit: AuditDep
) -> User:
    user = User(
        id=uuid.uuid4(),
        username=body.username,
        display_name=body.display_name,
        role=body.role,
        password_hash=await ctx.passwords.hash_async(body.password),
    )
    db.add(user)
    try:
        await db.flush()
    except IntegrityError as exc:
        raise ConflictError(f"username {body.username!r} is taken", field="username") from exc
    await audit.record(AuditAction.create, "User", user.id)
    await audit.commit()
    return user


@router.get("", response_model=Page[UserPublic])
async def list_users(
    db: DbDep,
    _: AdminDep,
    page: PageDep,
    role: Role | None = None,
    active: bool | None = None,
    q: Annotated[str | None, Query(max_length=100, description="name or username contains")] = None,
) -> Page[UserPublic]:
    query = select(User).order_by(User.username)
    if role is not None:
        query = query.where(User.role == role)
    if active is not None:
        query = query.where(User.active == active)
    if q:
        pattern = f"%{q}%"
        query = query.where(or_(User.username.ilike(pattern), User.display_name.ilike(pattern)))
    rows, total = await fetch_page(db, query, page)
    return page.wrap([UserPublic.model_validate(r) for r in rows], total)


async def _get(db: DbDep, user_id: uuid.UUID) -> User:
    user = await db.get(User, user_id)
    if user is None:
        raise NotFoundError("no such user")
    return user


@router.get("/{user_id}", response_model=UserPublic, responses=problem_responses(404))
async def read_user(user_id: uuid.UUID, db: DbDep, _: AdminDep) -> User:
    return await _get(db, user_id)


@router.patch("/{user_id}", response_model=UserPublic, responses=problem_responses(404))
async def update_user(
    user_id: uuid.UUID,
    body: UserUpdate,
    db: DbDep,
    ctx: CtxDep,
    admin: AdminDep,
    audit: AuditDep,
) -> User:
    """Change an account; ``active: false`` deactivates it and ends its sign-ins at once."""
    user = await _get(db, user_id)
    changes = body.model_dump(exclude_unset=True, exclude_none=True)
    if user.id == admin.id and (
        changes.get("active") is False or changes.get("role", "admin") != "admin"
    ):
        raise RuleViolation(
            "an admin cannot deactivate or demote their own account", field="active"
        )
    if "password" in changes:
        user.password_hash = await ctx.passwords.hash_async(changes.pop("password"))
        user.failed_sign_ins, user.locked_until = 0, None  # a new password unlocks
        await signin.revoke_subject(db, user.id)
    for key, value in changes.items():
        setattr(user, key, value)
    if changes.get("active") is False:
        await signin.revoke_subject(db, user.id)
    await audit.record(AuditAction.update, "User", user.id, detail={"fields": sorted(changes)})
    await audit.commit()
    return user
