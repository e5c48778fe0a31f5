"""Errors a user can act on: the CLI prints them as one line and exits non-zero."""

import os
from pathlib import Path


EXIT_USAGE = 2  # bad input or configuration: systemd does not restart it (RestartPreventExitStatus)
EXIT_TEMPFAIL = os.EX_TEMPFAIL  # 75: refused for now by something outside (a port another process holds)


class UserError(Exception):
    """Bad input from the user (recording, config, ROI, log): the message names the problem.

    `exit_status` is what the CLI exits with: 2 for input that stays bad until someone edits it;
    a subclass for a refusal that may clear by itself says 75 (EX_TEMPFAIL), which the unit
    restarts."""

    exit_status = EXIT_USAGE


def check_writable(path: Path) -> None:
    """UserError unless `path` can be written (tried: its folders made, and taken away again).

    For a verb that runs for minutes before it writes its output (a replay, the fault suite):
    a path it cannot write is refused before the work, not after it.  The check leaves nothing
    behind: an existing file stays as it is until the verb replaces it, and a new file (a probe
    in a folder, say) and the folders made for it are removed again, so the verb makes the
    folders when it writes.
    """
    existed = path.exists()
    made = missing_folders(path)
    try:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "a"):
                pass
        except (FileExistsError, NotADirectoryError) as exc:  # a file where a folder must be
            # the file in the way, not the path the error names (for /etc/passwd/x/f, mkdir
            # names /etc/passwd/x, where /etc/passwd is the file)
            blocker = next((p for p in reversed(path.parents) if p.exists() and not p.is_dir()),
                           exc.filename)
            raise UserError(f"cannot write {path}: {blocker} is not a folder") from None
        except OSError as exc:
            raise UserError(f"cannot write {path}: {exc.strerror}") from None
        if not existed:
            path.unlink(missing_ok=True)
    finally:
        remove_made_folders(made)


def missing_folders(path: Path) -> list[Path]:
    """The folders above `path` that do not exist, deepest first (what `remove_made_folders`
    takes away again once they are made)."""
    return [folder for folder in path.parents if not folder.exists()]


def remove_made_folders(made: list[Path]) -> None:
    """Remove the folders `missing_folders` named, deepest first, up to the first one that is
    not empty (something else was written there) or was not made after all."""
    for folder in made:
        try:
            folder.rmdir()
        except OSError:
            break
