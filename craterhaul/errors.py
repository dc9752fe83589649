"""Errors that are the user's to fix: the CLI prints their one-line message and exits 2."""


class UserError(Exception):
    """Bad input (a file, a flag, a command): the message names the field and the value."""
