"""Exceptions. `InputError` is a user error: the CLI prints its message and exits with code 2."""

import re
import sys


class IimdepthError(Exception):
    """Base class of the package's own errors."""


class InputError(IimdepthError, ValueError):
    """Bad user input (file, argument, config). The message names the input and what is wrong."""


def one_line(text: object) -> str:
    """`text` on one line: a library's message that spans several (configparser's, OpenCV's), its lines
    joined by "; " and the whitespace collapsed."""
    return "; ".join(" ".join(line.split()) for line in str(text).splitlines() if line.strip())


def naming(source: object, exc: Exception) -> InputError:
    """`exc` as an `InputError` whose message starts with `source` (the input it is about), unless it
    already names it; for re-raising a lower layer's error where the input is known."""
    text, name = str(exc), str(source)
    # As a whole name, not a substring: a folder called "a" is not named by every word with an a in it.
    named = not name or re.search(rf"(?<![\w.-]){re.escape(name)}(?![\w-]|\.\w)", text)
    return InputError(text if named else f"{name}: {text}")


def finite_number(v: object) -> bool:
    """Whether a value read from a user's file is a real number (int or float, not a bool) within the range
    of a float: JSON and TOML read a 400-digit integer, on which ``math.isfinite`` raises OverflowError."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) <= sys.float_info.max


class InputWarning(UserWarning):
    """Something in the user's input was left out or is doubtful; the work goes on (the CLI prints it as
    one line, ``iimdepth: warning: ...``)."""

