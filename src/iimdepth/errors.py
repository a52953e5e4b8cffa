"""Exceptions. `InputError` is a user error: the CLI prints its message and exits with code 2."""


class IimdepthError(Exception):
    """Base class of the package's own errors."""


class InputError(IimdepthError, ValueError):
    """Bad user input (file, argument, config). The message names the input and what is wrong."""

