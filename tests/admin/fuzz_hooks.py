"""Schemathesis hooks of the served fuzzing (``tests/admin/test_served.py``), loaded by
``st run`` through ``SCHEMATHESIS_HOOKS``.

The fuzzer works under one admin's sign-in, and access tokens die with their sign-in.
``GET /users`` lists that admin, so stateful chains (``GET /users`` then ``PATCH
/users/{user_id}``) would give it a new password, which rightly ends all its sign-ins: every
later request would be answered 401. Only that one change is held back: a ``PATCH`` of the
fuzzer's own account is sent without ``password``; every other field, every other account
and every other operation are fuzzed as generated.
"""

from __future__ import annotations

import os
from typing import Any

import schemathesis

#: The id of the account the fuzzer is signed in as.
SIGNED_IN_USER_ENV = "TELEMED_FUZZ_SIGNED_IN_USER"


@schemathesis.hook
def before_call(context: Any, case: Any, kwargs: dict[str, Any]) -> None:
    keep = os.environ.get(SIGNED_IN_USER_ENV)
    operation = case.operation
    if (
        keep
        and operation.method.upper() == "PATCH"
        and operation.path == "/users/{user_id}"
        and str((case.path_parameters or {}).get("user_id")) == keep
        and isinstance(case.body, dict)
        and "password" in case.body
    ):
        case.body = {k: v for k, v in case.body.items() if k != "password"}
