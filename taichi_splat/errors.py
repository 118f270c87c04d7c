"""Errors that the command line turns into exit code 2 with a one-line message."""


class InputError(ValueError):
    """Bad user input: a file, a field or a value. The message names which."""
