"""Generic view folders (e.g. Lytro / LFToolbox exports ``NAME_RR_CC.png``) and one reader for any
light-field folder (`read_lightfield`).

A pattern is a file name with ``{v}`` (view row, top to bottom) and ``{u}`` (view column, left to
right) fields standing for integers and ``*`` for any text, e.g. ``"*_{v}_{u}.png"`` or
``"view_{v}-{u}.tif"``. Indices may start at 0 or 1 (or anywhere): the smallest becomes 0.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from iimdepth.errors import InputError
from iimdepth.io.images import IMAGE_SUFFIXES, read_image
from iimdepth.lightfield import LightField

#: Tried in order when no pattern is given.
DEFAULT_PATTERNS = ("*_{v}_{u}.*", "*{v}_{u}.*", "*_r{v}_c{u}.*")


def pattern_to_regex(pattern: str) -> re.Pattern:
    if pattern.count("{v}") != 1 or pattern.count("{u}") != 1:
        raise InputError(f"view pattern {pattern!r} must contain {{v}} and {{u}} exactly once each")
    out = ""
    for token in re.split(r"(\{v\}|\{u\}|\*)", pattern):
        if token == "{v}":
            out += r"(?P<v>\d+)"
        elif token == "{u}":
            out += r"(?P<u>\d+)"
        elif token == "*":
            out += r".*?"
        else:
            out += re.escape(token)
    return re.compile(f"^{out}$", re.IGNORECASE)


def match_views(folder: Path, pattern: str) -> dict[tuple[int, int], Path]:
    """The image files of `folder` whose names match `pattern`, by view index (v, u) as in the names."""
    rx = pattern_to_regex(pattern)
    found: dict[tuple[int, int], Path] = {}
    for f in sorted(folder.iterdir()):
        if not f.is_file() or f.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        m = rx.match(f.name)
        if m:
            key = (int(m.group("v")), int(m.group("u")))
            if key in found:
                raise InputError(f"{folder}: two files for view {key}: {found[key].name} and {f.name}")
            found[key] = f
    return found


def pattern_from_name(name: str) -> str:
    """A pattern for a view file name: its first two numbers as {v} and {u} (e.g. img-3-4.png ->
    img-{v}-{u}.png), or the generic example where it has fewer."""
    parts = re.split(r"(\d+)", name)
    numbers = [i for i, part in enumerate(parts) if part.isdigit()]
    if len(numbers) < 2:
        return "*_{v}_{u}.png"
    parts[numbers[0]], parts[numbers[1]] = "{v}", "{u}"
    return "".join(parts)


def view_grid_pattern(files: list[Path]) -> tuple[str, int, int] | None:
    """``(pattern, n_v, n_u)`` where the image `files` are named like the views of one complete grid of at
    least 3x3 (the pattern of the first name matches every name, once per index pair of the rectangle);
    else None. A hint, not a reader: a series of captures could be named so too."""
    files = [Path(f) for f in files]
    if len(files) < 9:
        return None
    pattern = pattern_from_name(files[0].name)
    if "{v}" not in pattern:
        return None
    rx = pattern_to_regex(pattern)
    keys = set()
    for f in files:
        m = rx.match(f.name)
        if not m:
            return None
        keys.add((int(m.group("v")), int(m.group("u"))))
    vs, us = {v for v, _ in keys}, {u for _, u in keys}
    n_v, n_u = max(vs) - min(vs) + 1, max(us) - min(us) + 1
    if n_v < 3 or n_u < 3 or len(keys) != len(files) or len(keys) != n_v * n_u:
        return None
    return pattern, n_v, n_u


def read_view_folder(path: str | os.PathLike, *, pattern: str | None = None) -> LightField:
    """Read a folder of views named by `pattern` into a `LightField` (no ground truth)."""
    folder = Path(path)
    if not folder.exists():
        raise InputError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    patterns = (pattern,) if pattern else DEFAULT_PATTERNS
    found: dict[tuple[int, int], Path] = {}
    for p in patterns:
        found = match_views(folder, p)
        if found:
            used = p
            break
    if not found:
        tried = ", ".join(repr(p) for p in patterns)
        raise InputError(f"{folder}: no view images match {tried} (give the file pattern with --pattern)")
    vs = sorted({v for v, _ in found})
    us = sorted({u for _, u in found})
    v0, u0 = vs[0], us[0]
    n_v, n_u = vs[-1] - v0 + 1, us[-1] - u0 + 1
    # counted, not listed: one stray file named like a view (a screenshot's date and time) spans a grid of
    # 20240102 x 123457 indices, and listing its holes took all memory
    n_missing = n_v * n_u - len(found)
    if n_missing:
        from itertools import islice

        holes = ((v, u) for v in range(v0, v0 + n_v) for u in range(u0, u0 + n_u) if (v, u) not in found)
        shown = ", ".join(f"(v={v}, u={u})" for v, u in islice(holes, 5)) + (" ..." if n_missing > 5 else "")
        spread = ""
        if n_missing > len(found):  # mostly holes: name the files at the far corner, the likely strays
            far = sorted({found[k].name for k in found if k[0] == vs[-1] or k[1] == us[-1]})[:3]
            spread = f"; the grid reaches that far because of {', '.join(far)}: move stray files out"
        raise InputError(f"{folder}: {n_missing} view(s) missing from the {n_v}x{n_u} grid: {shown}{spread}")
    first_path = found[(v0, u0)]
    first = read_image(first_path)
    views = np.empty((n_v, n_u) + first.shape, np.float32)
    for (v, u), f in found.items():
        img = first if f == first_path else read_image(f)
        if img.shape != first.shape:
            raise InputError(
                f"{f}: view is {img.shape[1]}x{img.shape[0]} with {img.shape[2]} channel(s), but "
                f"{first_path.name} is {first.shape[1]}x{first.shape[0]} with {first.shape[2]}"
            )
        views[v - v0, u - u0] = img
    return LightField(views=views, meta={"source": str(folder), "format": "views", "pattern": used})


def read_lightfield(path: str | os.PathLike, *, pattern: str | None = None) -> LightField:
    """Read an HCI scene folder or a generic view folder (detected from the file names)."""
    from iimdepth.io.hci import is_hci_folder, read_hci

    folder = Path(path)
    if not folder.exists():
        raise InputError(f"{folder}: no such file or folder")
    if folder.is_dir() and not pattern and is_hci_folder(folder):
        return read_hci(folder)
    if folder.is_dir() and not any(folder.iterdir()):
        raise InputError(f"{folder}: empty folder")
    return read_view_folder(folder, pattern=pattern)
