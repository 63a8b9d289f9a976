"""Embedded data at rest: a service's workdir and database files are its user's alone.

The SQLite file holds MRNs, names and clinical notes; any local user who can read it
bypasses the access rules and the audit trail. So a service, at start:

- sets its umask to :data:`PRIVATE_UMASK` (everything it creates from then on: 0600 files,
  0700 folders),
- creates its workdir 0700 (the database file itself is created 0600 by
  :func:`shared.db.engine.make_engine`, and SQLite gives ``-wal`` and ``-shm`` the mode of
  the database file),
- and warns, in its log and on stderr, about a workdir or database file that other users
  can open (made by an older version, or by hand); it does not change them itself: the
  operator decides (``chmod 700`` / ``chmod 600``).
"""

from __future__ import annotations

import logging
import os
import stat
import sys
from pathlib import Path

from shared.db.engine import database_files

logger = logging.getLogger(__name__)

#: The umask of a service process: no access for group or others.
PRIVATE_UMASK = 0o077
PRIVATE_DIR, PRIVATE_FILE = 0o700, 0o600


def exposed(paths: list[Path]) -> list[str]:
    """One message per existing path that group or other users can access.

    Parameters
    ----------
    paths : list of Path
        Folders (0700 expected) and files (0600 expected); missing ones are skipped.

    Returns
    -------
    list of str
        What is open and the command that closes it, e.g. ``/srv/w is readable by other
        users (mode 0755, want 0700): chmod 700 /srv/w``.
    """
    out = []
    for path in paths:
        try:
            info = path.stat()
        except FileNotFoundError:
            continue
        mode = stat.S_IMODE(info.st_mode)
        if not mode & 0o077:
            continue
        want = PRIVATE_DIR if stat.S_ISDIR(info.st_mode) else PRIVATE_FILE
        how = "readable by" if mode & 0o044 else "open to"
        where = path.resolve()
        out.append(
            f"{where} is {how} other users (mode {mode:04o}, want {want:04o}): "
            f"chmod {want:o} {where}"
        )
    return out


def prepare_workdir(workdir: Path, database_url: str) -> list[str]:
    """Make what this process creates private, create ``workdir`` 0700, and warn loudly
    about the workdir or database files other users can access.

    Parameters
    ----------
    workdir : Path
        The service's embedded data folder.
    database_url : str
        Its database; a SQLite file's ``-wal`` and ``-shm`` are checked with it.

    Returns
    -------
    list of str
        The warnings, each logged (``WARNING``, where logging is configured) and shown on
        stderr (printed, unless a log handler already writes there): a service's log may
        go elsewhere, and whoever starts it should see them.
    """
    os.umask(PRIVATE_UMASK)
    workdir.mkdir(mode=PRIVATE_DIR, parents=True, exist_ok=True)
    warnings = exposed([workdir, *database_files(database_url)])
    for message in warnings:
        if logger.hasHandlers():
            logger.warning("%s", message)
        if not _logged_to_stderr(logger):
            print(f"WARNING: {message}", file=sys.stderr)
    return warnings


def _logged_to_stderr(log: logging.Logger) -> bool:
    """Whether a handler that ``log``'s records reach writes to stderr."""
    current: logging.Logger | None = log
    while current is not None:
        for handler in current.handlers:
            if isinstance(handler, logging.StreamHandler) and handler.stream is sys.stderr:
                return log.isEnabledFor(logging.WARNING) and handler.level <= logging.WARNING
        if not current.propagate:
            break
        current = current.parent
    return False
