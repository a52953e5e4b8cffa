"""TOML files (optics, training configs) read with errors that name the file."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

from iimdepth.errors import InputError


def read_toml(path: str | os.PathLike, *, what: str = "TOML file") -> dict:
    """Parse `path`; `InputError` naming it when it is missing or not valid TOML."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such {what}")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:  # TOMLDecodeError, UnicodeDecodeError, or int()'s (an integer of over 4300 digits)
        raise InputError(f"{path}: not a valid TOML file ({exc})") from None
    except RecursionError:
        raise InputError(f"{path}: not a valid TOML file (arrays or tables nested too deeply to read)") from None
