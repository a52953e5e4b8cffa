"""The HCI 4D light-field benchmark folder format (Honauer et al., ACCV 2016).

A scene folder holds ``input_Cam000.png`` .. ``input_Cam{N-1}.png`` (Cam = num_cams_x * v + u, row-major
from the top-left camera), ``parameters.cfg`` (INI: intrinsics, extrinsics, meta) and optionally
``gt_disp_lowres.pfm`` / ``gt_depth_lowres.pfm`` for the centre view. A folder may hold only the star
of a square grid (the centre row and column and both diagonals, as EPINET distributes the HCI scenes);
its missing views are NaN and ``meta["views_present"]`` marks the views read
(`iimdepth.lightfield.LightField.views_present`).

References
----------
.. [1] K. Honauer, O. Johannsen, D. Kondermann, B. Goldluecke, "A Dataset and Evaluation Methodology for
   Depth Estimation on 4D Light Fields", ACCV 2016.
"""

from __future__ import annotations

import configparser
import os
import re
from pathlib import Path

import numpy as np

from iimdepth.errors import InputError, one_line
from iimdepth.io.atomic import atomic_dir
from iimdepth.io.images import read_image, write_image
from iimdepth.io.pfm import read_pfm, write_pfm
from iimdepth.lightfield import LightField

VIEW_PATTERN = re.compile(r"^input_Cam(\d{3})\.png$")
CFG_NAME = "parameters.cfg"
GT_DISP = "gt_disp_lowres.pfm"
GT_DEPTH = "gt_depth_lowres.pfm"

#: Fields a parameters.cfg must have: the view grid and what disparity <-> depth needs.
REQUIRED_FIELDS: dict[str, tuple[str, ...]] = {
    "intrinsics": ("focal_length_mm", "image_resolution_x_px", "image_resolution_y_px", "sensor_size_mm"),
    "extrinsics": ("num_cams_x", "num_cams_y", "baseline_mm", "focus_distance_m"),
}


def star_cams(n_v: int, n_u: int) -> set[int]:
    """Camera numbers of the star of a square odd grid: the centre row and column and both diagonals
    (the 33 views of a 9x9 grid that EPINET's distribution of the HCI scenes keeps)."""
    if n_v != n_u or n_v % 2 == 0:
        return set()
    c = n_v // 2
    return {v * n_u + u for v in range(n_v) for u in range(n_u) if v == c or u == c or v == u or v + u == 2 * c}


#: The summary `iimdepth decode` writes beside its ``views/`` folder (and its figures).
DECODE_SUMMARY = "decode.json"


def decoded_views_folder(path: str | os.PathLike) -> Path | None:
    """The ``views/`` folder of an `iimdepth decode` result folder, or None: such a folder is read as its
    views (its contact sheet and lens overlay are figures, not captures to run)."""
    p = Path(path)
    views = p / "views"
    if (p / DECODE_SUMMARY).is_file() and views.is_dir() and any(VIEW_PATTERN.match(f.name) for f in views.iterdir()):
        return views
    return None


def is_hci_folder(path: str | os.PathLike) -> bool:
    p = Path(path)
    return p.is_dir() and (any(VIEW_PATTERN.match(f.name) for f in p.iterdir()) or decoded_views_folder(p) is not None)


def _number(text: str) -> int | float | str:
    """A cfg value as int, float or the text; an integer too long for a float's range is read as a float
    (inf), so the finiteness checks see it (a 400-digit integer overflowed them)."""
    try:
        value = int(text)
        if abs(value) < 2**63:
            return value
        return float(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return text


def read_cfg(path: str | os.PathLike) -> dict[str, dict[str, int | float | str]]:
    """Parse parameters.cfg into ``{section: {key: value}}`` and check the required fields."""
    path = Path(path)
    # no interpolation: a '%' in a value (an author's "100%") is text, not a syntax error raised on reading it
    parser = configparser.ConfigParser(interpolation=None)
    try:
        with open(path, encoding="utf-8") as f:
            parser.read_file(f)
    except (configparser.Error, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a valid INI file ({exc.__class__.__name__}: {one_line(exc)})") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc})") from None
    params = {s: {k: _number(v) for k, v in parser[s].items()} for s in parser.sections()}
    missing = [
        f"[{s}] {k}" for s, keys in REQUIRED_FIELDS.items() for k in keys if k not in params.get(s, {})
    ]
    if missing:
        raise InputError(f"{path}: missing field(s) {', '.join(missing)}")
    for s, keys in REQUIRED_FIELDS.items():
        for k in keys:
            if not isinstance(params[s][k], (int, float)) or not np.isfinite(params[s][k]):
                raise InputError(f"{path}: [{s}] {k} must be a finite number, got {params[s][k]!r}")
    return params


#: ``[meta] kind`` of scenes whose cfg holds no camera (zeros in its camera fields): `iimdepth decode`'s
#: views and light fields written from arrays; their depth is in disparity pixels.
NO_CAMERA_KINDS = ("iim-decoded", "no-camera")


def write_cfg(path: str | os.PathLike, params: dict[str, dict]) -> None:
    parser = configparser.ConfigParser(interpolation=None)  # as read_cfg reads it: '%' is text
    for section, values in params.items():
        parser[section] = {k: repr(v) if isinstance(v, float) else str(v) for k, v in values.items()}
    with open(path, "w", encoding="utf-8") as f:
        parser.write(f)


def _check_same_shape(img: np.ndarray, first: np.ndarray, path: Path, first_path: Path) -> None:
    if img.shape != first.shape:
        raise InputError(
            f"{path}: view is {img.shape[1]}x{img.shape[0]} with {img.shape[2]} channel(s), but "
            f"{first_path.name} is {first.shape[1]}x{first.shape[0]} with {first.shape[2]}"
        )


def read_hci(path: str | os.PathLike) -> LightField:
    """Read an HCI-format scene folder into a `LightField` (GT disparity/depth when present).

    Raises `InputError` naming the file and the problem for a missing folder, missing or extra views,
    views of unequal size or channel count, a cfg with missing fields, or a corrupt PFM.
    """
    folder = Path(path)
    if not folder.exists():
        raise InputError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder (an HCI scene is a folder of input_CamNNN.png views)")
    folder = decoded_views_folder(folder) or folder
    cams = {}
    for f in folder.iterdir():
        m = VIEW_PATTERN.match(f.name)
        if m:
            cams[int(m.group(1))] = f
    if not cams:
        raise InputError(f"{folder}: no views found (expected input_Cam000.png, input_Cam001.png, ...)")

    cfg_path = folder / CFG_NAME
    params: dict = {}
    if cfg_path.exists() and not cfg_path.is_file():
        raise InputError(f"{cfg_path}: not a file (the scene's camera parameters belong in it)")
    if cfg_path.is_file():
        params = read_cfg(cfg_path)
        grid = [params["extrinsics"]["num_cams_y"], params["extrinsics"]["num_cams_x"]]
        if not all(isinstance(n, (int, float)) and not isinstance(n, bool) and n >= 1 and float(n).is_integer()
                   for n in grid):
            raise InputError(f"{cfg_path}: num_cams_y / num_cams_x must be positive whole numbers, got "
                             f"{grid[0]!r} / {grid[1]!r}")
        n_v, n_u = (int(n) for n in grid)
    else:
        side = int(round(np.sqrt(len(cams))))
        if side * side != len(cams):
            raise InputError(
                f"{folder}: {len(cams)} views and no {CFG_NAME} to give the grid; cannot infer a square grid"
            )
        n_v = n_u = side
    n = n_v * n_u
    # counted from the views found, not from range(n): a cfg grid of 99999999999 x 3 took all memory
    extra = sorted(i for i in cams if i >= n)
    n_missing = n - (len(cams) - len(extra))
    missing = [i for i in range(min(n, len(cams) + 6)) if i not in cams]  # the first few, to name them
    # a star has 4 n - 3 views: a grid too large for the views found has none (and is not enumerated)
    star_fits = n_v == n_u and n_v % 2 == 1 and 4 * n_v - 3 <= len(cams) and star_cams(n_v, n_u) <= set(cams)
    if n_missing and not star_fits:
        names = ", ".join(f"input_Cam{i:03d}.png" for i in missing[:5]) + (" ..." if n_missing > 5 else "")
        raise InputError(f"{folder}: {n_missing} of {n} views missing for a {n_v}x{n_u} grid: {names}")
    if extra:
        names = ", ".join(f"input_Cam{i:03d}.png" for i in extra[:5])
        raise InputError(f"{folder}: views beyond the {n_v}x{n_u} grid of {CFG_NAME}: {names}")

    first_cam = min(cams)
    first = read_image(cams[first_cam])
    # a star-only folder (EPINET's distribution): the missing views are NaN and `views_present` says so
    views = np.full((n_v, n_u) + first.shape, np.nan, np.float32) if n_missing else np.empty((n_v, n_u) + first.shape, np.float32)
    # OpenCV releases the GIL while decoding a PNG, so a small thread pool decodes views on every core
    # (a loop used one). map() yields in order, so the first bad view is the one reported.
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max(1, min(4, os.cpu_count() or 1))) as ex:
        views[first_cam // n_u, first_cam % n_u] = first
        rest = sorted(set(cams) - {first_cam})
        for i, img in zip(rest, ex.map(read_image, [cams[i] for i in rest])):
            _check_same_shape(img, first, cams[i], cams[first_cam])
            views[i // n_u, i % n_u] = img

    def gt(name: str) -> np.ndarray | None:
        p = folder / name
        if not p.is_file():
            return None
        a = read_pfm(p)
        if a.ndim != 2 or a.shape != first.shape[:2]:
            raise InputError(f"{p}: ground truth has shape {a.shape}, views are {first.shape[:2]}")
        if not np.isfinite(a).any():  # NaN/Inf pixels are left out of the scores; none finite is no GT
            raise InputError(f"{p}: ground truth has no finite value (all NaN or infinite)")
        return a

    meta = {"source": str(folder), "format": "hci", "params": params}
    depth = gt(GT_DEPTH)
    unit = _depth_unit(folder, params)
    if depth is not None and unit:  # without a unit the GT depth is kept but not scored (run compares units)
        meta["depth_unit"] = unit
    if n_missing:
        present = np.zeros((n_v, n_u), bool)
        present.flat[sorted(cams)] = True
        meta["views_present"] = present
    return LightField(views=views, disparity=gt(GT_DISP), depth=depth, meta=meta)


def _depth_unit(folder: Path, params: dict) -> str | None:
    """The unit of ``gt_depth_lowres.pfm``: ``[meta] depth_unit`` of the cfg (`write_hci`), else the
    ``depth_unit`` of the ``scene.json`` that `iimdepth synth` writes beside it; None when neither says."""
    unit = params.get("meta", {}).get("depth_unit")
    if isinstance(unit, str) and unit:
        return unit
    desc = folder / "scene.json"
    if desc.is_file():
        import json

        try:
            unit = json.loads(desc.read_text(encoding="utf-8")).get("depth_unit")
        except (ValueError, OSError, AttributeError, RecursionError):  # RecursionError: nesting too deep
            return None
        return unit if isinstance(unit, str) and unit else None
    return None


def write_hci(
    lf: LightField, path: str | os.PathLike, *, params: dict | None = None, overwrite: bool = False, bits: int = 8
) -> Path:
    """Write a `LightField` as an HCI scene folder, atomically (a temporary folder renamed at the end).

    ``params`` (cfg sections) defaults to ``lf.meta['params']``; the grid fields are set from the views.
    A light field without camera fields (one built from arrays) gets zeros for them and ``[meta] kind =
    "no-camera"``, so the folder reads back and `iimdepth run` gives its depth in disparity pixels.
    """
    if not isinstance(lf, LightField):
        raise InputError(f"write_hci writes a LightField, got {type(lf).__name__}")
    target = Path(path)
    n_v, n_u = lf.grid
    h, w = lf.size
    params = {s: dict(v) for s, v in (params if params is not None else lf.meta.get("params", {})).items()}
    params.setdefault("intrinsics", {}).update(image_resolution_x_px=w, image_resolution_y_px=h)
    params.setdefault("extrinsics", {}).update(num_cams_x=n_u, num_cams_y=n_v)
    lacking = [(sec, k) for sec, keys in REQUIRED_FIELDS.items() for k in keys if k not in params[sec]]
    if lacking:
        for sec, k in lacking:
            params[sec][k] = 0.0
        params.setdefault("meta", {}).setdefault("kind", "no-camera")
    if lf.depth is not None and isinstance(lf.meta.get("depth_unit"), str):  # read back by read_hci
        params.setdefault("meta", {})["depth_unit"] = lf.meta["depth_unit"]
    with atomic_dir(target, overwrite=overwrite) as tmp:
        present = lf.views_present
        for v in range(n_v):
            for u in range(n_u):
                if not present[v, u]:
                    continue
                write_image(tmp / f"input_Cam{v * n_u + u:03d}.png", lf.views[v, u], bits=bits)
        write_cfg(tmp / CFG_NAME, params)
        if lf.disparity is not None:
            write_pfm(tmp / GT_DISP, lf.disparity)
        if lf.depth is not None:
            write_pfm(tmp / GT_DEPTH, lf.depth)
    return target
