"""Visit (Encounter) rules shared by the routes."""

from __future__ import annotations

from admin.schemas import VisitPublic
from shared.db import Encounter


def visit_public(visit: Encounter, show_comments: bool) -> VisitPublic:
    """The visit as the caller may see it: comments only for physicians."""
    public = VisitPublic.model_validate(visit)
    if not show_comments:
        public.comments = None
    return public
