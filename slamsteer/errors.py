"""Errors a user can fix: the CLI prints them as one line and exits with code 1."""


class UserError(Exception):
    """A problem with the user's input (file, flag, name) that the user can fix.

    The message must be one line and name the file, key or value that is wrong.
    """
