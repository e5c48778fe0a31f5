"""Errors a user can act on: the CLI prints them as one line and exits non-zero."""


class UserError(Exception):
    """Bad input from the user (recording, config, ROI, log): the message names the problem."""
