"""What an input path is: a raw capture, an HCI folder, a folder of views, or a batch of such inputs.

`detect_input` decides from names and files alone (nothing is decoded), so commands can refuse a wrong
kind of input before any work; `batch_items` lists the inputs of a batch folder; `default_input` is the
sample capture shipped in the package.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from iimdepth.errors import InputError
from iimdepth.io.capture import CAPTURE_JSON, folder_frames, napari_lf_files
from iimdepth.io.hci import is_hci_folder
from iimdepth.io.images import IMAGE_SUFFIXES
from iimdepth.io.views import DEFAULT_PATTERNS, match_views

__all__ = ["default_input", "detect_input", "batch_items", "result_folder"]


def default_input() -> Path:
    """The small capture shipped in the package (`iimdepth run` with no INPUT)."""
    return Path(str(resources.files("iimdepth") / "data" / "sample"))


def detect_input(path: str | os.PathLike) -> str:
    """What `path` is: ``"capture"`` (an EIA image or capture folder), ``"hci"``, ``"views"`` or ``"batch"``.

    A folder is a batch when it is none of the single inputs but holds inputs (files or folders).
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    if p.is_file():
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            raise InputError(f"{p}: not an image (expected one of {', '.join(IMAGE_SUFFIXES)}) nor a folder")
        return "capture"
    if is_hci_folder(p):
        return "hci"
    if (p / CAPTURE_JSON).is_file() or napari_lf_files(p) is not None:  # described by capture.json / metadata.txt
        return "capture"
    if any(match_views(p, pat) for pat in DEFAULT_PATTERNS):
        return "views"
    frames = folder_frames(p)
    if frames.has_calibration:  # a raw capture with its white/dark frames, or a series sharing them
        if len(frames.images) == 1:
            return "capture"
        if not frames.images and not any(e.is_dir() for e in p.iterdir() if not e.name.startswith(".")):
            raise InputError(f"{p}: holds calibration frames only ({', '.join(f.name for f in frames.calibration)}), "
                             f"no capture")
    entries = [e for e in p.iterdir() if not e.name.startswith(".")]
    if not entries:
        raise InputError(f"{p}: empty folder")
    made_by = result_folder(p)
    if made_by:  # its PNGs are depth maps and figures, not captures: as a batch each would "share" an output
        raise InputError(f"{p}: the result folder of `iimdepth {made_by}`, not a light field or capture "
                         f"(`iimdepth info {p}` describes it)")
    if any(e.is_dir() or e.suffix.lower() in IMAGE_SUFFIXES for e in entries):
        return "batch"
    raise InputError(f"{p}: holds no capture, light-field views, or folders of them")


#: The record `iimdepth run` writes into its result folder (read by batch reruns, `info`, the tests).
METRICS_NAME = "metrics.json"


def result_folder(folder: Path) -> str | None:
    """``"run"`` or ``"predict"`` where `folder` is what that command wrote (its record: metrics.json, or
    predict's disparity.pfm beside its colour figure), else None."""
    if (folder / METRICS_NAME).is_file():
        return "run"
    if (folder / "disparity.pfm").is_file() and (folder / "disparity_colour.png").is_file():
        return "predict"
    return None


def batch_items(folder: Path, exclude: tuple[str | None, ...] = (), *,
                ignored: list[dict] | None = None) -> list[Path]:
    """Image files and folders of `folder` (hidden ones and the `exclude` paths, e.g. the shared white and
    dark frames, left out).

    An entry that cannot be followed (a symbolic link loop, a link to nothing) is no input: it is left
    out with an `InputWarning` naming it, and appended to `ignored` (``{"input", "reason"}``) where given,
    so that one bad link does not stop a batch of good captures.
    """
    import warnings

    from iimdepth.errors import InputWarning

    skip = {Path(x).resolve() for x in exclude if x}
    items = []
    for e in sorted(folder.iterdir()):
        if e.name.startswith("."):
            continue
        try:
            real = e.resolve(strict=True)
        except (OSError, RuntimeError) as exc:  # RuntimeError: Python < 3.13 on a symlink loop
            reason = ("a symbolic link loop" if isinstance(exc, RuntimeError) or getattr(exc, "errno", 0) == 40
                      else "a link to nothing" if e.is_symlink() else f"unreadable ({exc.strerror or exc})")
            warnings.warn(f"{e}: {reason}, left out", InputWarning, stacklevel=2)
            if ignored is not None:
                ignored.append({"input": str(e), "reason": reason})
            continue
        if real in skip:
            continue
        if e.is_dir() and (real == folder.resolve() or real in folder.resolve().parents):
            # a link to the batch folder itself or above it: following it would run the batch in itself
            reason = "a symbolic link loop (it points to the batch folder or one above it)"
            warnings.warn(f"{e}: {reason}, left out", InputWarning, stacklevel=2)
            if ignored is not None:
                ignored.append({"input": str(e), "reason": reason})
            continue
        if e.is_dir() or e.suffix.lower() in IMAGE_SUFFIXES:
            items.append(e)
    return items
