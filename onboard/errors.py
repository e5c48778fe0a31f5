"""Errors a user can act on: the CLI prints them as one line and exits non-zero."""

from pathlib import Path


class UserError(Exception):
    """Bad input from the user (recording, config, ROI, log): the message names the problem."""


def check_writable(path: Path, *, remove: bool = False) -> None:
    """UserError unless `path` can be written (its folder made if need be).

    For a verb that runs for minutes before it writes its output (a replay, the fault suite):
    a path it cannot write is refused before the work, not after it.  An existing file is left as
    it is until the verb replaces it; a new one is not left behind (nor, with `remove`, an
    existing one: a probe file in a folder).
    """
    existed = path.exists()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a"):
            pass
    except (FileExistsError, NotADirectoryError) as exc:  # a file where a folder must be
        raise UserError(f"cannot write {path}: {exc.filename} is not a folder") from None
    except OSError as exc:
        raise UserError(f"cannot write {path}: {exc.strerror}") from None
    if remove or not existed:
        path.unlink(missing_ok=True)
