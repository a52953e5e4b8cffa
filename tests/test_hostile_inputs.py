"""Hostile inputs across the commands (issue 18): each case asserts the exit code, one error line that
names the input, no traceback, and that nothing was written or left stale. Plus a rerun of `run` over an
earlier complete result, SIGKILLed at several points (`iimdepth.io.atomic.KILL_ENV`), which must leave
that folder either the earlier complete result or the new one.

The inputs are tiny (24-40 px views, a 9x9-lens capture) and built once per module; the cases run in
process through click's CliRunner, the kills in subprocesses.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from iimdepth.cli import cli

# -- tiny inputs, built once ------------------------------------------------------------------------------


def _hci(folder: Path, seed: int = 0, size: int = 24, views: int = 9, gt: bool = True) -> Path:
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    lf = generate(seed, size=size, views=views, disparity_range=(-1.0, 1.0), supersample=1)
    if not gt:
        lf = type(lf)(views=lf.views, meta=lf.meta)
    return write_hci(lf, folder)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.io.capture import write_capture
    from iimdepth.io.images import write_image
    from iimdepth.synth import generate

    root = tmp_path_factory.mktemp("inputs")
    d = {"root": root}
    d["hci"] = _hci(root / "scene")
    d["hci5"] = _hci(root / "scene5", views=5)
    lf = generate(3, size=24, views=9, family="specimen", disparity_range=(-1.0, 1.0), supersample=1)
    cap = simulate_capture(lf, seed=3)
    d["capture"] = write_capture(cap, root / "capture")
    write_image(root / "eia.png", cap.eia / max(float(cap.eia.max()), 1e-6))
    d["eia"] = root / "eia.png"
    write_image(root / "tiny.png", np.full((5, 5), 0.5, np.float32))
    d["tiny"] = root / "tiny.png"
    write_image(root / "flat_white.png", np.full(cap.eia.shape[:2], 0.7, np.float32))
    d["flat_white"] = root / "flat_white.png"
    write_image(root / "small_white.png", np.full((40, 40), 0.7, np.float32))
    d["small_white"] = root / "small_white.png"
    (root / "notes.txt").write_text("not an image")
    d["text"] = root / "notes.txt"
    (root / "garbage.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    d["garbage_png"] = root / "garbage.png"
    (root / "bad.pfm").write_bytes(b"Pf\n4 4\n-1.0\n\x00\x00")
    d["bad_pfm"] = root / "bad.pfm"
    (root / "bad.safetensors").write_bytes(b"\x00" * 16)
    d["bad_weights"] = root / "bad.safetensors"
    (root / "lattice.json").write_text("{not json")
    d["bad_lattice"] = root / "lattice.json"
    (root / "a_file").write_text("x")
    d["file"] = root / "a_file"
    (root / "empty").mkdir()
    d["empty"] = root / "empty"
    (root / "bad.toml").write_text("[model\nname = ")
    d["bad_toml"] = root / "bad.toml"
    (root / "unknown_model.toml").write_text('[model]\nname = "x"\n')
    d["unknown_model"] = root / "unknown_model.toml"
    (root / "train.toml").write_text('[model]\nname = "cnn3d2d"\n')
    d["train_cfg"] = root / "train.toml"
    return d


def _variant(src: Path, dst: Path, edit) -> Path:
    """A copy of the HCI scene `src` with `edit(dst)` applied (a cfg value, a GT file, a view)."""
    import shutil

    shutil.copytree(src, dst)
    edit(dst)
    return dst


def _cfg_value(key: str, value: str):
    def edit(d: Path) -> None:
        p = d / "parameters.cfg"
        lines = [f"{key} = {value}" if line.split("=")[0].strip() == key else line
                 for line in p.read_text().splitlines()]
        p.write_text("\n".join(lines) + "\n")
    return edit


def _gt(values):
    def edit(d: Path) -> None:
        from iimdepth.io.pfm import write_pfm

        write_pfm(d / "gt_disp_lowres.pfm", np.full((24, 24), values, np.float32))
    return edit


def _capture_json(edit):
    """An edit of a capture folder's capture.json (`_variant`): ``edit(desc)`` changes the loaded dict."""
    def apply(d: Path) -> None:
        desc = json.loads((d / "capture.json").read_text())
        edit(desc)
        (d / "capture.json").write_text(json.dumps(desc))
    return apply


def _constant_views(d: Path) -> None:
    """Every view of an HCI folder one grey: no texture anywhere."""
    from iimdepth.io.images import write_image

    for f in d.glob("input_Cam*.png"):
        write_image(f, np.full((24, 24, 3), 0.5, np.float32))


def _readme_optics(d: Path) -> None:
    (d / "README").write_text("SUMMARY OF OPTICAL PARAMETERS\n-----\npixel-size abc um\npitch 125 um\n"
                              "focal-length 2433 um\nmagnification 20 x\n")


def _tiff(path: Path, a: np.ndarray, **kwargs) -> Path:
    import tifffile

    tifffile.imwrite(path, a, **kwargs)
    return path


def _tiff_views(folder: Path, view, n: int = 9) -> Path:
    """A generic view folder (``view_RR_CC.tif``) of n x n float TIFF views, ``view(v, u)`` each."""
    import tifffile

    folder.mkdir(parents=True)
    for v in range(n):
        for u in range(n):
            a = view(v, u)
            tifffile.imwrite(folder / f"view_{v:02d}_{u:02d}.tif", a,
                             photometric="rgb" if a.ndim == 3 and a.shape[-1] == 3 else "minisblack")
    return folder


def _textured(shape, scale=1.0, seed=0):
    return lambda v, u: (np.random.default_rng(seed + 9 * v + u).uniform(0.2, 0.8, shape) * scale).astype(np.float32)


def _toml(t: Path, text: str) -> Path:
    (t / "c.toml").write_text(text)
    return t / "c.toml"


def _weights_with(t: Path, info: dict) -> Path:
    """A copy of the shipped EPINET weights whose JSON beside it says `info`."""
    import shutil

    from iimdepth.models.inference import WEIGHTS_DIR

    shutil.copy(WEIGHTS_DIR / "epinet.safetensors", t / "w.safetensors")
    (t / "w.json").write_text(json.dumps(info))
    return t / "w.safetensors"


def _folder(p: Path, *files: str) -> Path:
    """A folder holding `files` (a user's own, small text files)."""
    p.mkdir(parents=True, exist_ok=True)
    for f in files:
        (p / f).parent.mkdir(parents=True, exist_ok=True)
        (p / f).write_text("the user's own")
    return p


def _snapshot(p: Path):
    """The state of an output location: None (absent), bytes (a file), or {relative path: bytes}."""
    if not os.path.lexists(p):
        return None
    if p.is_file():
        return p.read_bytes()
    return {str(f.relative_to(p)): (f.read_bytes() if f.is_file() else None) for f in sorted(p.rglob("*"))}


def _copy(src: Path, dst: Path) -> Path:
    """A copy of the file or folder `src` at `dst` (parents made): an input a case may put at risk."""
    import shutil

    dst.parent.mkdir(parents=True, exist_ok=True)
    (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
    return dst


def _readonly(root: Path, *argv: str) -> tuple[list[str], list[str], list]:
    """(argv with ``{ro}`` replaced by a new folder in a read-only one, names to expect, nothing watched)."""
    out = str(_readonly_folder(root) / "o")
    return [a.replace("{ro}", out) for a in argv], [out], []


def _readonly_folder(root: Path) -> Path:
    if os.geteuid() != 0:
        ro = root / "readonly"
        ro.mkdir(exist_ok=True)
        ro.chmod(0o555)
        return ro
    for p in (Path("/proc/sys"),):  # root writes anywhere but on a read-only file system
        if p.is_dir() and not os.access(p, os.W_OK):
            return p
    pytest.skip("no read-only folder available to this user")


# -- the battery --------------------------------------------------------------------------------------------
# Each case: (id, build(inputs, tmp) -> (argv, names the message must contain one of, output paths that
# must stay as they were), exit code).

def _out_file(i, t):
    return i["file"], [i["file"].name]


CASES = [
    # run
    ("run-missing-input", lambda i, t: (["run", str(t / "nope"), "--out", str(t / "o")], ["nope"], [t / "o"]), 2),
    ("run-text-file", lambda i, t: (["run", str(i["text"]), "--out", str(t / "o")], ["notes.txt"], [t / "o"]), 2),
    ("run-empty-folder", lambda i, t: (["run", str(i["empty"]), "--out", str(t / "o")], ["empty"], [t / "o"]), 2),
    ("run-out-is-a-file", lambda i, t: (["run", str(i["hci"]), "--out", str(i["file"])], ["a_file"], [i["file"]]), 2),
    ("run-out-below-a-file", lambda i, t: (["run", str(i["hci"]), "--out", str(i["file"] / "sub")], ["a_file"],
                                           [i["file"]]), 2),
    ("run-out-read-only", lambda i, t: _readonly(t, "run", str(i["hci"]), "--out", "{ro}"), 2),
    ("run-out-holds-user-files", lambda i, t: (["run", str(i["hci"]), "--out", str(_folder(t / "mine", "thesis.tex")),
                                                "--quiet"], ["mine"], [t / "mine"]), 2),
    ("run-cfg-sensor-size-0", lambda i, t: (["run", str(_variant(i["hci"], t / "s0",
                                                                 _cfg_value("sensor_size_mm", "0"))),
                                             "--out", str(t / "o"), "--method", "epi-st", "--quiet"],
                                            ["parameters.cfg"], [t / "o"]), 2),
    ("run-cfg-negative-baseline", lambda i, t: (["run", str(_variant(i["hci"], t / "s1",
                                                                     _cfg_value("baseline_mm", "-1"))),
                                                 "--out", str(t / "o"), "--method", "epi-st", "--quiet"],
                                                ["parameters.cfg"], [t / "o"]), 2),
    ("run-cfg-not-ini", lambda i, t: (["run", str(_variant(i["hci"], t / "s2", lambda d: (d / "parameters.cfg")
                                                           .write_text("garbage\n[x]\n= ="))),
                                       "--out", str(t / "o"), "--quiet"], ["parameters.cfg"], [t / "o"]), 2),
    ("run-cfg-text-value", lambda i, t: (["run", str(_variant(i["hci"], t / "s3",
                                                              _cfg_value("focal_length_mm", "abc"))),
                                          "--out", str(t / "o"), "--quiet"], ["parameters.cfg"], [t / "o"]), 2),
    ("run-gt-all-nan", lambda i, t: (["run", str(_variant(i["hci"], t / "s4", _gt(np.nan))), "--out", str(t / "o"),
                                      "--method", "epi-st", "--quiet"], ["gt_disp_lowres.pfm"], [t / "o"]), 2),
    ("run-gt-all-inf", lambda i, t: (["run", str(_variant(i["hci"], t / "s5", _gt(np.inf))), "--out", str(t / "o"),
                                      "--method", "epi-st", "--quiet"], ["gt_disp_lowres.pfm"], [t / "o"]), 2),
    ("run-view-of-other-size", lambda i, t: (["run", str(_variant(i["hci"], t / "s6", lambda d: __import__(
        "iimdepth.io.images", fromlist=["x"]).write_image(d / "input_Cam007.png", np.zeros((10, 10, 3), np.float32)))),
        "--out", str(t / "o"), "--quiet"], ["input_Cam007.png"], [t / "o"]), 2),
    ("run-5x5-views", lambda i, t: (["run", str(i["hci5"]), "--out", str(t / "o"), "--method", "epi-st", "--quiet"],
                                    ["scene5"], [t / "o"]), 2),
    ("run-views-5-with-a-network", lambda i, t: (["run", str(i["hci"]), "--out", str(t / "o"), "--method", "cnn3d2d",
                                                  "--views", "5", "--quiet"], ["cnn3d2d"], [t / "o"]), 2),
    ("run-views-disagree", lambda i, t: (["run", str(i["hci"]), "--out", str(t / "o"), "--views", "5", "-o",
                                          "n_views=7", "--quiet"], ["--views"], [t / "o"]), 2),
    ("run-unknown-method", lambda i, t: (["run", str(i["hci"]), "--out", str(t / "o"), "--method", "nope"], ["nope"],
                                         [t / "o"]), 2),
    ("run-bad-method-option", lambda i, t: (["run", str(i["hci"]), "--out", str(t / "o"), "--method", "epi-st", "-o",
                                             "bogus=1"], ["epi-st"], [t / "o"]), 2),
    ("run-missing-optics", lambda i, t: (["run", str(i["hci"]), "--out", str(t / "o"), "--optics", str(t / "x.toml")],
                                         ["x.toml"], [t / "o"]), 2),
    ("run-white-on-views", lambda i, t: (["run", str(i["hci"]), "--out", str(t / "o"), "--white", str(i["eia"])],
                                         ["scene"], [t / "o"]), 2),
    ("run-capture-5x5-px", lambda i, t: (["run", str(i["tiny"]), "--out", str(t / "o"), "--quiet"], ["tiny.png"],
                                         [t / "o"]), 2),
    ("run-flat-white-frame", lambda i, t: (["run", str(i["eia"]), "--white", str(i["flat_white"]), "--out",
                                            str(t / "o"), "--quiet"], ["flat_white.png"], [t / "o"]), 2),
    ("run-white-of-other-size", lambda i, t: (["run", str(i["eia"]), "--white", str(i["small_white"]), "--out",
                                               str(t / "o"), "--quiet"], ["eia.png", "small_white.png"], [t / "o"]), 2),
    ("run-garbage-png", lambda i, t: (["run", str(i["garbage_png"]), "--out", str(t / "o"), "--quiet"],
                                      ["garbage.png"], [t / "o"]), 2),
    ("run-white-is-the-capture", lambda i, t: (["run", str(i["eia"]), "--white", str(i["eia"]), "--out",
                                                str(t / "o"), "--quiet"], ["white frame is the capture"], [t / "o"]), 2),
    ("run-white-with-nan", lambda i, t: (["run", str(_tiff(t / "eia.tif", np.ones((60, 60), np.float32))), "--white",
                                          str(_tiff(t / "white_nan.tif", np.full((60, 60), np.nan, np.float32))),
                                          "--out", str(t / "o"), "--quiet"], ["white_nan.tif"], [t / "o"]), 2),
    ("run-constant-views", lambda i, t: (["run", str(_variant(i["hci"], t / "flat", _constant_views)), "--out",
                                          str(t / "o"), "--method", "cost-volume", "--quiet"], ["constant"],
                                         [t / "o"]), 2),
    ("run-capture-json-meta-not-an-object", lambda i, t: (["run", str(_variant(i["capture"], t / "c1", _capture_json(
        lambda d: d.update(meta="oops")))), "--out", str(t / "o"), "--quiet"], ["capture.json"], [t / "o"]), 2),
    ("run-capture-json-eia-null", lambda i, t: (["run", str(_variant(i["capture"], t / "c2", _capture_json(
        lambda d: d.update(eia=None)))), "--out", str(t / "o"), "--quiet"], ["capture.json"], [t / "o"]), 2),
    ("run-capture-json-white-level-text", lambda i, t: (["run", str(_variant(i["capture"], t / "c3", _capture_json(
        lambda d: d["meta"].update(white_level="lots")))), "--out", str(t / "o"), "--quiet"], ["capture.json"],
        [t / "o"]), 2),
    ("run-float-views-in-0-255", lambda i, t: (["run", str(_tiff_views(t / "f255", _textured((24, 24, 3), 255.0))),
                                                "--out", str(t / "o"), "--method", "cost-volume", "--quiet"],
                                               ["view_00_00.tif: float pixel values"], [t / "o"]), 2),
    ("run-view-with-nan", lambda i, t: (["run", str(_tiff_views(t / "fnan", lambda v, u: np.where(
        np.eye(24, dtype=bool)[..., None] & (v == 2), np.nan, _textured((24, 24, 3))(v, u)).astype(np.float32))),
        "--out", str(t / "o"), "--method", "cost-volume", "--quiet"], ["view_02_00.tif: 72 NaN"], [t / "o"]), 2),
    ("run-uint32-views", lambda i, t: (["run", str(_tiff_views(t / "u32", lambda v, u: np.full((24, 24), 7, np.uint32))),
                                        "--out", str(t / "o"), "--quiet"], ["uint32 pixels"], [t / "o"]), 2),
    ("run-views-one-px-high", lambda i, t: (["run", str(_tiff_views(t / "thin", _textured((1, 40)))), "--out",
                                             str(t / "o"), "--method", "cost-volume", "--quiet"],
                                            ["thin: views of 40x1 px"], [t / "o"]), 2),
    ("run-out-in-proc", lambda i, t: (["run", str(i["hci"]), "--out", "/proc/iimdepth_out", "--quiet"],
                                      ["/proc/iimdepth_out"], []), 2),
    ("run-min-confidence-leaves-nothing", lambda i, t: (["run", str(_hci(t / "s40", size=40)), "--out", str(t / "o"),
                                                         "--method", "cost-volume", "--min-confidence", "1", "--quiet"],
                                                        ["--min-confidence 1 leaves no pixel"], [t / "o"]), 2),
    ("run-default-method-with-an-option-it-lacks", lambda i, t: (["run", str(i["hci"]), "--out", str(t / "o"), "-o",
                                                                  "disparity_range=[-1, 1]", "--quiet"],
                                                                 ["the default method is cnn3d2d-cv"], [t / "o"]), 2),
    ("run-tiff-stack", lambda i, t: (["run", str(_tiff(t / "stack.tif", np.zeros((5, 40, 40), np.uint16),
                                                       photometric="minisblack")), "--out",
                                      str(t / "o"), "--quiet"], ["stack.tif: a stack of images (5 along pages"],
                                     [t / "o"]), 2),
    # decode
    ("decode-missing", lambda i, t: (["decode", str(t / "nope.png"), "--out", str(t / "o")], ["nope.png"],
                                     [t / "o"]), 2),
    ("decode-out-is-a-file", lambda i, t: (["decode", str(i["capture"]), "--out", str(i["file"])], ["a_file"],
                                           [i["file"]]), 2),
    ("decode-out-below-a-file", lambda i, t: (["decode", str(i["capture"]), "--out", str(i["file"] / "x")],
                                              ["a_file"], [i["file"]]), 2),
    ("decode-out-read-only", lambda i, t: _readonly(t, "decode", str(i["capture"]), "--out", "{ro}"), 2),
    ("decode-out-not-empty", lambda i, t: (["decode", str(i["capture"]), "--out", str(_folder(t / "full", "x"))],
                                           ["full"], [t / "full"]), 2),
    ("decode-overwrite-onto-its-capture", lambda i, t: (["decode", str(_copy(i["capture"], t / "c")), "--out",
                                                        str(t / "c"), "--overwrite"], ["is the input"], [t / "c"]), 2),
    ("decode-overwrite-onto-a-folder-holding-it", lambda i, t: (
        ["decode", str(_copy(i["capture"], t / "above" / "c")), "--out", str(t / "above"), "--overwrite"],
        ["holds the input"], [t / "above"]), 2),
    ("decode-overwrite-onto-the-white-frames-folder", lambda i, t: (
        ["decode", str(i["eia"]), "--white", str(_copy(i["flat_white"], t / "w" / "white.png")), "--out", str(t / "w"),
         "--overwrite"], ["white.png"], [t / "w"]), 2),
    ("decode-views-folder", lambda i, t: (["decode", str(i["hci"]), "--out", str(t / "o")], ["scene"], [t / "o"]), 2),
    ("decode-5x5-px", lambda i, t: (["decode", str(i["tiny"]), "--out", str(t / "o")], ["tiny.png"], [t / "o"]), 2),
    ("decode-bad-lattice", lambda i, t: (["decode", str(i["capture"]), "--lattice", str(i["bad_lattice"]), "--out",
                                          str(t / "o")], ["lattice.json"], [t / "o"]), 2),
    ("decode-flat-white", lambda i, t: (["decode", str(i["eia"]), "--white", str(i["flat_white"]), "--out",
                                         str(t / "o")], ["flat_white.png"], [t / "o"]), 2),
    # predict
    ("predict-out-is-a-file", lambda i, t: (["predict", str(i["hci"]), "--out", str(i["file"])], ["a_file"],
                                            [i["file"]]), 2),
    ("predict-out-below-a-file", lambda i, t: (["predict", str(i["hci"]), "--out", str(i["file"] / "x")], ["a_file"],
                                               [i["file"]]), 2),
    ("predict-out-read-only", lambda i, t: _readonly(t, "predict", str(i["hci"]), "--out", "{ro}"), 2),
    ("predict-on-a-capture", lambda i, t: (["predict", str(i["capture"]), "--out", str(t / "o")], ["capture"],
                                           [t / "o"]), 2),
    ("predict-5x5-views", lambda i, t: (["predict", str(i["hci5"]), "--out", str(t / "o")], ["scene5"], [t / "o"]), 2),
    ("predict-bad-weights", lambda i, t: (["predict", str(i["hci"]), "--weights", str(i["bad_weights"]), "--out",
                                           str(t / "o")], ["bad.safetensors"], [t / "o"]), 2),
    ("predict-missing-weights", lambda i, t: (["predict", str(i["hci"]), "--weights", str(t / "w.safetensors"),
                                               "--out", str(t / "o")], ["w.safetensors"], [t / "o"]), 2),
    ("predict-gt-all-nan", lambda i, t: (["predict", str(_variant(i["hci"], t / "s7", _gt(np.nan))), "--out",
                                          str(t / "o")], ["gt_disp_lowres.pfm"], [t / "o"]), 2),
    # evaluate
    ("evaluate-out-is-a-file", lambda i, t: (["evaluate", str(i["hci"]), "--methods", "epi-st", "--out",
                                              str(i["file"])], ["a_file"], [i["file"]]), 2),
    ("evaluate-out-below-a-file", lambda i, t: (["evaluate", str(i["hci"]), "--methods", "epi-st", "--out",
                                                 str(i["file"] / "x")], ["a_file"], [i["file"]]), 2),
    ("evaluate-missing-scene", lambda i, t: (["evaluate", str(t / "nope"), "--out", str(t / "o")], ["nope"],
                                             [t / "o"]), 2),
    ("evaluate-unknown-method", lambda i, t: (["evaluate", str(i["hci"]), "--methods", "zzz", "--out",
                                               str(t / "o")], ["zzz"], [t / "o"]), 2),
    ("evaluate-gt-too-small", lambda i, t: (["evaluate", str(i["hci"]), "--methods", "epi-st", "--out", str(t / "o"),
                                             "--no-wmf", "--no-figures"], ["scene"], [t / "o"]), 2),
    ("evaluate-gt-all-nan", lambda i, t: (["evaluate", str(_variant(i["hci"], t / "s8", _gt(np.nan))), "--methods",
                                           "epi-st", "--out", str(t / "o")], ["gt_disp_lowres.pfm"], [t / "o"]), 2),
    ("evaluate-interval-too-large", lambda i, t: (["evaluate", str(i["hci"]), "--methods", "cost-volume", "--interval",
                                                   "5", "--border", "0", "--out", str(t / "o")], ["the largest interval that fits is 1"],
                                                  [t / "o"]), 2),
    ("evaluate-5x5-views", lambda i, t: (["evaluate", str(i["hci5"]), "--methods", "epi-st", "--border", "0",
                                          "--out", str(t / "o")], ["scene5"], [t / "o"]), 2),
    # info
    ("info-missing", lambda i, t: (["info", str(t / "nope")], ["nope"], []), 2),
    ("info-corrupt-pfm", lambda i, t: (["info", str(i["bad_pfm"])], ["bad.pfm"], []), 2),
    ("info-corrupt-weights", lambda i, t: (["info", str(i["bad_weights"])], ["bad.safetensors"], []), 2),
    ("info-garbage-png", lambda i, t: (["info", str(i["garbage_png"])], ["garbage.png"], []), 2),
    ("info-readme-optics-not-a-number", lambda i, t: (["info", str(_variant(i["capture"], t / "c4", _readme_optics))],
                                                      ["README: optical parameter line 'pixel-size abc um'"],
                                                      []), 2),
    ("info-tiff-time-series", lambda i, t: (["info", str(_tiff(t / "series.ome.tif", np.zeros((3, 40, 40), np.uint16),
                                                               metadata={"axes": "TYX"}))], ["series.ome.tif"], []), 2),
    ("predict-constant-views", lambda i, t: (["predict", str(_variant(i["hci"], t / "flat", _constant_views)),
                                              "--out", str(t / "o")], ["constant"], [t / "o"]), 2),
    ("run-cfg-is-a-folder", lambda i, t: (["run", str(_variant(i["hci"], t / "s10", lambda d: (
        (d / "parameters.cfg").unlink(), (d / "parameters.cfg").mkdir()))), "--out", str(t / "o"), "--quiet"],
        ["parameters.cfg: not a file"], [t / "o"]), 2),
    ("run-cfg-fractional-grid", lambda i, t: (["run", str(_variant(i["hci"], t / "s11", _cfg_value("num_cams_x", "9.7"))),
                                               "--out", str(t / "o"), "--quiet"], ["num_cams_y / num_cams_x"],
                                              [t / "o"]), 2),
    ("info-cfg-not-ini", lambda i, t: (["info", str(_variant(i["hci"], t / "s9", lambda d: (d / "parameters.cfg")
                                                             .write_text("garbage\n[x]\n= =")))],
                                       ["parameters.cfg"], []), 2),
    ("evaluate-option-name", lambda i, t: (["evaluate", str(_hci(t / "s40", size=40)), "--methods", "cost-volume",
                                            "--option", "cost-volume.name=epi-st", "--out", str(t / "o")],
                                           ["unknown option name"], [t / "o"]), 2),
    ("evaluate-border-too-large-without-gt", lambda i, t: (["evaluate", str(_hci(t / "nogt", size=40, gt=False)),
                                                            "--methods", "cost-volume", "--border", "25", "--out",
                                                            str(t / "o")], ["--border 25 leaves no pixel"],
                                                           [t / "o"]), 2),
    ("evaluate-negative-border", lambda i, t: (["evaluate", str(i["hci"]), "--methods", "cost-volume", "--border",
                                                "-1", "--out", str(t / "o")], ["--border must be"], [t / "o"]), 2),
    ("info-weights-bad-options-json", lambda i, t: (["info", str(_weights_with(t, {"model": "epinet",
                                                                                  "options": [1, 2]}))],
                                                    ["w.json: 'options' must be a JSON object"], []), 2),
    ("info-weights-unknown-model", lambda i, t: (["info", str(_weights_with(t, {"model": "nosuch"}))],
                                                 ["w.safetensors: unknown model 'nosuch'"], []), 2),
    ("info-html", lambda i, t: (["info", str(_folder(t / "h", "report.html") / "report.html")],
                                ["does not describe .html files"], []), 2),
    ("run-boolean-option-not-true-or-false", lambda i, t: (["run", str(i["hci"]), "--method", "cost-volume", "-o",
                                                            "colour=maybe", "--out", str(t / "o")],
                                                           ["option colour must be true or false, got 'maybe'"],
                                                           [t / "o"]), 2),
    ("evaluate-boolean-option-not-true-or-false", lambda i, t: (["evaluate", str(i["hci"]), "--methods",
                                                                 "occlusion-cv", "--option", "occlusion-cv.colour=no",
                                                                 "--out", str(t / "o")],
                                                                ["option colour must be true or false, got 'no'"],
                                                                [t / "o"]), 2),
    ("run-hybrid-net-method-not-a-method", lambda i, t: (["run", str(i["hci"]), "--method", "cnn3d2d-cv", "-o",
                                                          "net_method=3", "--out", str(t / "o")],
                                                         ["net_method must be a depth method or its name"], [t / "o"]), 2),
    ("run-network-tile-too-small", lambda i, t: (["run", str(i["hci"]), "--method", "cnn3d2d", "-o", "tile=8",
                                                  "--out", str(t / "o")], ["option tile must be an integer >= 16"],
                                                 [t / "o"]), 2),
    # synth
    ("synth-one-view", lambda i, t: (["synth", str(t / "v1"), "--size", "16", "--views", "1", "--eia"],
                                     ["--views must be an odd number >= 3"], [t / "v1"]), 2),
    ("synth-out-is-a-file", lambda i, t: (["synth", str(i["file"]), "--size", "16"], ["a_file"], [i["file"]]), 2),
    ("synth-out-below-a-file", lambda i, t: (["synth", str(i["file"] / "x"), "--size", "16"], ["a_file"],
                                             [i["file"]]), 2),
    ("synth-out-read-only", lambda i, t: _readonly(t, "synth", "{ro}", "--size", "16"), 2),
    ("synth-scene-exists", lambda i, t: (["synth", str(_folder(t / "syn", "benchmark_000000/x").parent / "syn"),
                                          "--size", "16"], ["benchmark_000000"], [t / "syn"]), 2),
    # train
    ("train-missing-config", lambda i, t: (["train", "--config", str(t / "no.toml")], ["no.toml"], []), 2),
    ("train-invalid-toml", lambda i, t: (["train", "--config", str(i["bad_toml"])], ["bad.toml"], []), 2),
    ("train-unknown-model", lambda i, t: (["train", "--config", str(i["unknown_model"])], ["unknown_model.toml"],
                                          []), 2),
    ("train-out-is-a-file", lambda i, t: (["train", "--config", str(i["train_cfg"]), "--out", str(i["file"])],
                                          ["a_file"], [i["file"]]), 2),
    ("train-out-below-a-file", lambda i, t: (["train", "--config", str(i["train_cfg"]), "--out",
                                              str(i["file"] / "run")], ["a_file"], [i["file"]]), 2),
    ("train-lr-nan", lambda i, t: (["train", "--config", str(_toml(t, "[model]\nname = \"cnn3d2d\"\n[train]\n"
                                                                 "lr = nan\n"))], ["lr must be a positive number"], []), 2),
    ("train-validation-every-0", lambda i, t: (["train", "--config", str(_toml(t, "[validation]\nevery = 0\n"))],
                                               ["every must be an integer >= 1"], []), 2),
    ("train-section-not-a-table-with-out", lambda i, t: (["train", "--config", str(_toml(t, "train = 5\n")), "--out",
                                                          str(t / "run")], ["[train]: must be a table"], []), 2),
    ("train-export-without-best", lambda i, t: (["train", "--config", str(_toml(t, f"[train]\nout = '{t / 'r'}'\n")),
                                                 "--export", str(t / "w.safetensors")], ["no such run folder"],
                                                [t / "w.safetensors"]), 2),
    ("train-export-below-a-file", lambda i, t: (["train", "--config", str(i["train_cfg"]), "--export",
                                                 str(i["file"] / "w.safetensors")], ["a_file"], [i["file"]]), 2),
]


def test_the_battery_is_large_and_spans_the_commands():
    assert len(CASES) >= 40
    assert {c[0].split("-")[0] for c in CASES} == {"run", "decode", "predict", "evaluate", "info", "synth", "train"}


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_hostile_input_is_refused_in_one_line_naming_it(case, inputs, tmp_path):
    name, build, code = case
    argv, names, watched = build(inputs, tmp_path)
    before = {p: _snapshot(p) for p in watched}
    siblings = sorted(p.name for p in tmp_path.iterdir())
    r = CliRunner().invoke(cli, argv)
    assert r.exception is None or isinstance(r.exception, SystemExit), (name, r.exception, r.output)
    assert r.exit_code == code, (name, r.output)
    assert "Traceback" not in r.output
    errors = [line for line in r.stderr.splitlines() if line.startswith("iimdepth: error:")]
    assert len(errors) == 1, (name, r.stderr)
    tail = r.stderr[r.stderr.index("iimdepth: error:"):].rstrip("\n")
    assert "\n" not in tail, (name, tail)  # one line: nothing of the message spills onto more
    assert any(n in errors[0] for n in names), (name, errors[0])
    for p, state in before.items():  # nothing written, nothing changed
        assert _snapshot(p) == state, (name, p)
    assert sorted(p.name for p in tmp_path.iterdir()) == siblings, name  # no temporary left beside


def test_a_scene_too_small_to_score_still_gets_its_depth(inputs, tmp_path):
    """A 24x24 scene with GT: the HCI rules' 15 px border leaves no pixel to score, so run and predict
    warn in one line and write the depth without scores (evaluate, whose job is the scores, refuses)."""
    r = CliRunner().invoke(cli, ["run", str(inputs["hci"]), "--out", str(tmp_path / "o"), "--method", "epi-st",
                                 "--quiet"])
    assert r.exit_code == 0, r.output
    warned = [line for line in r.stderr.splitlines() if line.startswith("iimdepth: warning:")]
    assert len(warned) == 1 and "15 px" in warned[0] and "without scores" in warned[0]
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["ground_truth"] is None and any("15 px" in w for w in m["input"]["warnings"])
    assert "without scores" in (tmp_path / "o" / "report.html").read_text()


def test_a_cfg_of_another_image_size_is_warned_about(inputs, tmp_path):
    """parameters.cfg says 512x512 px, the views are 24x24: depth takes them as a crop of that sensor, and
    run says so (a resized scene would need the cfg corrected)."""
    scene = _variant(inputs["hci"], tmp_path / "s", lambda d: [_cfg_value(k, "512")(d) for k in
                                                              ("image_resolution_x_px", "image_resolution_y_px")])
    r = CliRunner().invoke(cli, ["run", str(scene), "--out", str(tmp_path / "o"), "--method", "epi-st", "--quiet"])
    assert r.exit_code == 0, r.output
    assert any("gives 512x512 px, the views are 24x24" in line for line in r.stderr.splitlines()
               if line.startswith("iimdepth: warning:"))


def test_views_named_otherwise_run_with_pattern_and_a_failed_batch_of_them_says_so(inputs, tmp_path):
    """Views named img-V-U.png are no layout run detects: as a folder of images named like a grid whose
    first holds no lens lattice, run refuses it before any capture runs and names the --pattern that
    reads it (each image failed its lattice fit before); with --pattern they are one light field."""
    import shutil

    folder = tmp_path / "odd"
    folder.mkdir()
    for i in range(81):
        shutil.copy(inputs["hci"] / f"input_Cam{i:03d}.png", folder / f"img-{i // 9}-{i % 9}.png")
    r = CliRunner().invoke(cli, ["run", str(folder), "--out", str(tmp_path / "b"), *_RUN])
    assert r.exit_code == 2 and not (tmp_path / "b").exists()
    assert "--pattern 'img-{v}-{u}.png'" in r.stderr and "9x9 light field" in r.stderr
    r = CliRunner().invoke(cli, ["run", str(folder), "--pattern", "img-{v}-{u}.png", "--out", str(tmp_path / "o"),
                                 *_RUN])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["input"]["kind"] == "views" and m["input"]["grid"] == [9, 9] and m["settings"]["pattern"]
    r = CliRunner().invoke(cli, ["run", str(inputs["eia"]), "--pattern", "img-{v}-{u}.png", "--out",
                                 str(tmp_path / "p"), *_RUN])
    assert r.exit_code == 2 and "not a folder" in r.stderr


def test_a_white_frame_of_another_sensor_area_is_warned_about(tmp_path):
    """A white frame shifted by half a lens against the capture (another sensor area or alignment) decodes
    nonsense views: run says so in one warning line; the capture's own white frame gives none."""
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.io.images import write_image
    from iimdepth.synth import generate

    cap = simulate_capture(generate(5, size=40, views=9, family="specimen", disparity_range=(-1.0, 1.0),
                                    supersample=1), pitch=12.0, seed=5)
    top = float(max(cap.eia.max(), cap.white.max()))
    write_image(tmp_path / "eia.png", cap.eia / top)
    write_image(tmp_path / "white.png", cap.white / top)
    write_image(tmp_path / "white_shifted.png", np.roll(cap.white, (6, 6), axis=(0, 1)) / top)
    for white, warned in (("white.png", False), ("white_shifted.png", True)):
        r = CliRunner().invoke(cli, ["run", str(tmp_path / "eia.png"), "--white", str(tmp_path / white), "--out",
                                     str(tmp_path / white.split(".")[0]), *_RUN])
        assert r.exit_code == 0, r.output
        lines = [line for line in r.stderr.splitlines() if "off the white frame's lattice" in line]
        assert len(lines) == int(warned) and all(line.startswith("iimdepth: warning:") for line in lines)


def test_one_line_joins_a_librarys_multi_line_message():
    from iimdepth.errors import one_line

    opencv = ("OpenCV(4.10.0) /io/opencv/modules/imgcodecs/src/loadsave.cpp:802: error: (-215:Assertion failed)\n"
              "  !buf.empty() in function 'imdecode_'\n")
    assert one_line(opencv) == ("OpenCV(4.10.0) /io/opencv/modules/imgcodecs/src/loadsave.cpp:802: error: "
                                "(-215:Assertion failed); !buf.empty() in function 'imdecode_'")



def test_naming_looks_for_the_input_as_a_whole_name():
    """A one-letter folder name was "named" by any message holding that letter, so the error came out
    without it; a file inside the input, or the input at the end of a sentence, still names it."""
    from iimdepth.errors import naming

    assert str(naming("a", ValueError("cannot read the views"))) == "a: cannot read the views"
    assert str(naming("/d/a", ValueError("/d/a/0_0.png: truncated"))) == "/d/a/0_0.png: truncated"
    assert str(naming("scene", ValueError("bad frame in scene."))) == "bad frame in scene."
    assert str(naming("scene", ValueError("scene.png is empty"))) == "scene: scene.png is empty"
    assert str(naming("", ValueError("x"))) == "x"

# -- positive counterparts: what the fixes let through ------------------------------------------------------

#: A quick run: the fastest method, no filter, small renders, one subdivision level.
_FAST = ["--no-wmf", "--quiet", "--render-size", "64", "--densify-levels", "1"]
_RUN = ["--method", "epi-st", *_FAST]


@pytest.mark.slow
def test_views_reach_the_method_and_o_n_views_still_works(inputs, tmp_path):
    scene = _hci(tmp_path / "scene40", seed=1, size=40)
    for argv, key in ((["--views", "5"], "a"), (["-o", "n_views=5"], "b")):
        out = tmp_path / key
        r = CliRunner().invoke(cli, ["run", str(scene), "--out", str(out), "--method", "cost-volume", "-o",
                                     "n_labels=9", *_FAST, *argv])
        assert r.exit_code == 0, r.output
        m = json.loads((out / "metrics.json").read_text())
        assert m["method"]["n_views"] == 5 and m["method"]["interval"] == 2  # 5 views at interval 2 in 9x9
    a = np.asarray(__import__("iimdepth.io.pfm", fromlist=["x"]).read_pfm(tmp_path / "a" / "disparity_raw.pfm"))
    b = np.asarray(__import__("iimdepth.io.pfm", fromlist=["x"]).read_pfm(tmp_path / "b" / "disparity_raw.pfm"))
    assert np.array_equal(a, b)  # --views 5 is -o n_views=5


def test_a_batch_with_a_symlink_loop_runs_the_good_inputs_and_names_the_loop(inputs, tmp_path):
    batch = tmp_path / "batch"
    batch.mkdir()
    _hci(batch / "good", seed=2, size=40)
    os.symlink("loop", batch / "loop")
    os.symlink(batch, batch / "self")  # a link back to the batch folder: a loop that resolves
    out = tmp_path / "out"
    from iimdepth.errors import InputWarning

    with pytest.warns(InputWarning) as caught:  # the CLI prints it as one line 'iimdepth: warning: ...'
        r = CliRunner().invoke(cli, ["run", str(batch), "--out", str(out), *_RUN, "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert "Traceback" not in r.output
    warned = [str(w.message) for w in caught if "loop" in str(w.message)]
    assert len(warned) == 2 and all("symbolic link loop" in w and "\n" not in w for w in warned)
    summary = json.loads((out / "batch.json").read_text())
    assert [Path(x["input"]).name for x in summary["complete"]] == ["good"]
    assert [Path(x["input"]).name for x in summary["ignored"]] == ["loop", "self"]


def test_a_batch_with_a_failure_exits_1_and_finishes_the_others(inputs, tmp_path):
    batch = tmp_path / "batch"
    batch.mkdir()
    _hci(batch / "good", seed=2, size=40)
    _gt(np.nan)(_hci(batch / "bad", seed=2, size=40))  # its GT: all NaN, of another size than the views
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["run", str(batch), "--out", str(out), *_RUN, "--workers", "1"])
    assert r.exit_code == 1, r.output
    failed = [line for line in r.stderr.splitlines() if line.startswith("FAILED")]
    assert len(failed) == 1 and "bad" in failed[0]
    assert (out / "good" / "metrics.json").is_file() and not (out / "bad").exists()


def test_decoded_views_without_optics_say_depth_is_in_pixels(inputs, tmp_path):
    r = CliRunner().invoke(cli, ["decode", str(inputs["capture"]), "--out", str(tmp_path / "d")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["run", str(tmp_path / "d" / "views"), "--out", str(tmp_path / "o"), *_RUN])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["depth"]["unit"] == "px" and any("carry no optics" in w for w in m["input"]["warnings"])


# -- result folders: rerun, user files, kills ----------------------------------------------------------------

def test_rerun_replaces_the_earlier_result_whole(inputs, tmp_path):
    """A scene with GT, then one without, into the same folder: no GT figure of the first is left."""
    with_gt = _hci(tmp_path / "gt", seed=1, size=40)
    without = _hci(tmp_path / "nogt", seed=1, size=40, gt=False)
    out = tmp_path / "out"
    assert CliRunner().invoke(cli, ["run", str(with_gt), "--out", str(out), *_RUN]).exit_code == 0
    assert (out / "gt_disparity_colour.png").is_file()
    r = CliRunner().invoke(cli, ["run", str(without), "--out", str(out), *_RUN])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["ground_truth"] is None and not (out / "gt_disparity_colour.png").exists()
    listed = json.loads((out / ".iimdepth-result.json").read_text())["entries"]
    assert sorted(p.name for p in out.iterdir() if p.name != ".iimdepth-result.json") == listed
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".part")]
    # a file the user put into the result is no part of it: the next rerun refuses to replace it
    (out / "my_notes.txt").write_text("mine")
    r = CliRunner().invoke(cli, ["run", str(with_gt), "--out", str(out), *_RUN])
    assert r.exit_code == 2 and "my_notes.txt" in r.stderr
    assert (out / "my_notes.txt").read_text() == "mine" and m == json.loads((out / "metrics.json").read_text())


def test_a_result_of_an_earlier_version_without_manifest_is_replaced_but_not_the_users_files(inputs, tmp_path):
    scene = _hci(tmp_path / "s", seed=1, size=40)
    out = tmp_path / "out"
    assert CliRunner().invoke(cli, ["run", str(scene), "--out", str(out), *_RUN]).exit_code == 0
    (out / ".iimdepth-result.json").unlink()  # as an earlier version wrote it: metrics.json lists the files
    assert CliRunner().invoke(cli, ["run", str(scene), "--out", str(out), *_RUN]).exit_code == 0
    assert (out / ".iimdepth-result.json").is_file()
    (out / ".iimdepth-result.json").unlink()
    (out / "thesis.tex").write_text("mine")
    r = CliRunner().invoke(cli, ["run", str(scene), "--out", str(out), *_RUN])
    assert r.exit_code == 2 and "thesis.tex" in r.stderr and (out / "thesis.tex").read_text() == "mine"


def test_an_out_that_is_a_link_to_a_folder_gets_the_result_there(tmp_path):
    from iimdepth.io.atomic import atomic_dir

    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "link").symlink_to(real)
    for text in ("old", "new"):
        with atomic_dir(tmp_path / "link", overwrite=True, manifest=True) as tmp:
            (tmp / "a.txt").write_text(text)
    assert (tmp_path / "link").is_symlink() and (real / "a.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "real"]


def _result_state(out: Path):
    return {p.name: p.read_bytes() for p in sorted(out.iterdir())} if out.is_dir() else None


# Where the kill lands: after a stage (the new result half-built in the hidden sibling), just before the
# swap (complete but not in place), right after it (in place, the old one not yet removed).
KILL_POINTS = ["after-load", "after-estimate", "after-write", "after-report", "before-swap", "after-swap"]


@pytest.fixture(scope="module")
def kill_scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("kill")
    return _hci(root / "old", seed=1, size=40), _hci(root / "new", seed=5, size=40, gt=False)


@pytest.mark.slow
@pytest.mark.parametrize("point", KILL_POINTS)
def test_a_killed_rerun_leaves_one_complete_result_or_the_other(point, kill_scenes, tmp_path):
    from iimdepth.io.atomic import KILL_ENV

    old_scene, new_scene = kill_scenes
    out = tmp_path / "out"
    assert CliRunner().invoke(cli, ["run", str(old_scene), "--out", str(out), *_RUN]).exit_code == 0
    old = _result_state(out)
    env = {**os.environ, KILL_ENV: point}
    p = subprocess.run([sys.executable, "-m", "iimdepth", "run", str(new_scene), "--out", str(out), *_RUN],
                       env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == -9, (point, p.returncode, p.stderr)  # it was killed where asked
    state = _result_state(out)
    if point == "after-swap":
        m = json.loads(state["metrics.json"])
        assert Path(m["input"]["path"]).name == "new" and "gt_disparity_colour.png" not in state
        listed = json.loads(state[".iimdepth-result.json"])["entries"]
        assert sorted(k for k in state if k != ".iimdepth-result.json") == listed  # whole and nothing else
    else:
        assert state == old, point  # byte for byte the earlier result
    # the next run removes what the killed one left beside the folder and completes
    r = CliRunner().invoke(cli, ["run", str(new_scene), "--out", str(out), *_RUN])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert "gt_disparity_colour.png" not in _result_state(out)


def test_a_kill_between_the_fallback_renames_is_repaired(tmp_path):
    """Where the file system cannot exchange two folders, the swap is two renames; a kill between them
    leaves the earlier result under a hidden name, which the next writer puts back."""
    from iimdepth.io import atomic

    out = tmp_path / "out"
    with atomic.atomic_dir(out, manifest=True) as tmp:
        (tmp / "a.txt").write_text("old")
    code = ("import sys; from pathlib import Path; from iimdepth.io import atomic\n"
            "atomic._exchange = lambda a, b: False  # as on a file system without renameat2\n"
            "with atomic.atomic_dir(Path(sys.argv[1]), overwrite=True, manifest=True) as tmp:\n"
            "    (tmp / 'b.txt').write_text('new')\n")
    p = subprocess.run([sys.executable, "-c", code, str(out)], env={**os.environ, atomic.KILL_ENV: "mid-swap"},
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == -9, p.stderr
    assert not out.exists() and len(list(tmp_path.glob(".out.*-old-*.part"))) == 1
    atomic.check_result_dir(out)  # the next run's first step
    assert (out / "a.txt").read_text() == "old" and not list(tmp_path.glob(".*part"))


@pytest.mark.slow
def test_a_killed_decode_leaves_a_part_folder_the_next_decode_removes(inputs, tmp_path):
    from iimdepth.io.atomic import KILL_ENV

    d = tmp_path / "d"
    assert CliRunner().invoke(cli, ["decode", str(inputs["capture"]), "--out", str(d)]).exit_code == 0
    before = _snapshot(d)
    p = subprocess.run([sys.executable, "-m", "iimdepth", "decode", str(inputs["capture"]), "--out", str(d),
                        "--overwrite", "--bits", "8"], env={**os.environ, KILL_ENV: "before-swap"},
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == -9, p.stderr
    assert _snapshot(d) == before  # the earlier decode, whole
    assert len([x for x in tmp_path.iterdir() if x.name.endswith(".part")]) == 1  # what the kill left
    older = tmp_path / ".d.zyxw9876.part"  # the form before the writer's PID was in the name
    older.mkdir()
    r = CliRunner().invoke(cli, ["decode", str(inputs["capture"]), "--out", str(d), "--overwrite"])
    assert r.exit_code == 0, r.output
    assert sorted(x.name for x in tmp_path.iterdir()) == ["d"]


def test_a_corrupt_png_gives_one_line_on_the_real_stderr(tmp_path):
    """OpenCV's decoder logs its own complaints straight to the process's stderr (which CliRunner does not
    see): the CLI silences them, so a corrupt view gives the one iimdepth line and nothing else."""
    bad = tmp_path / "garbage.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_LOG_LEVEL"}
    r = subprocess.run([sys.executable, "-m", "iimdepth", "info", str(bad)], capture_output=True, text=True, env=env)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"iimdepth: error: {bad}: a corrupt PNG: a PNG signature without "
                                             f"the header chunk (IHDR) that must follow it"], r.stderr
    # a file that is no PNG past its name reaches OpenCV, whose own log lines stay silent
    bad.write_bytes(b"GIF89a and then nothing")
    r = subprocess.run([sys.executable, "-m", "iimdepth", "info", str(bad)], capture_output=True, text=True, env=env)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"iimdepth: error: {bad}: cannot read image: a corrupt file, or not "
                                             f"the format its name says"], r.stderr


def test_result_folders_are_described_and_not_run_as_batches(tmp_path):
    """predict's and run's result folders hold PNGs that are maps and figures: info says what they are,
    run refuses them in one line (it took a predict folder for a batch of three captures)."""
    from iimdepth.io.images import write_image
    from iimdepth.io.pfm import write_pfm

    pr = tmp_path / "pr"
    pr.mkdir()
    write_pfm(pr / "disparity.pfm", np.linspace(-1, 2, 64, dtype=np.float32).reshape(8, 8))
    write_image(pr / "disparity_colour.png", np.zeros((8, 8, 3), np.float32))
    write_image(pr / "disparity.png", np.zeros((8, 8), np.float32))
    r = CliRunner().invoke(cli, ["info", str(pr)])
    assert r.exit_code == 0 and "result folder of iimdepth predict" in r.output and "values: -1 .. 2" in r.output
    r = CliRunner().invoke(cli, ["run", str(pr), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "the result folder of `iimdepth predict`" in r.stderr
    assert not (tmp_path / "o").exists()
    (pr / "disparity_colour.png").unlink()
    (pr / "metrics.json").write_text("{}")
    r = CliRunner().invoke(cli, ["run", str(pr), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "the result folder of `iimdepth run`" in r.stderr


@pytest.mark.parametrize("text, value", [("False", False), ("true", True), ("TRUE", True), ("3", 3), ("0.5", 0.5),
                                         ("[-1, 1]", [-1, 1]), ('"epinet"', "epinet"), ("epinet", "epinet")])
def test_option_values_are_read_alike_by_run_and_evaluate(text, value):
    """One reader for ``run -o`` and ``evaluate --option``: Python's True/False are booleans too (they
    were strings, which switched a boolean option on whatever they said)."""
    from iimdepth.commands import parse_option_value
    from iimdepth.commands.evaluate import _parse_options
    from iimdepth.commands.run import _parse_option

    assert parse_option_value(text) == value and type(parse_option_value(text)) is type(value)
    assert _parse_option(f"k={text}") == ("k", value)
    got = _parse_options((f"m.k={text}",))["m"]["k"]
    assert got == (tuple(value) if isinstance(value, list) else value)


def _png_bytes(seed: int = 0) -> bytes:
    import cv2

    img = (np.random.default_rng(seed).random((64, 48, 3)) * 255).astype(np.uint8)
    return cv2.imencode(".png", img)[1].tobytes()


@pytest.mark.parametrize("damage, words", [
    (lambda b: b[:len(b) // 2], "a PNG cut short: the file ends at"),
    (lambda b: b[:-12], "a PNG cut short"),                        # only the end chunk missing
    (lambda b: b[:len(b) // 2] + bytes([b[len(b) // 2] ^ 1]) + b[len(b) // 2 + 1:], "a corrupt PNG: its IDAT chunk"),
])
def test_a_damaged_png_is_named_in_one_line_without_libpngs_own(tmp_path, damage, words):
    """A PNG cut short printed 'libpng error: PNG input buffer is incomplete' on stderr (from the C library,
    beside our message) and was called 'not a decodable image'. It is checked chunk by chunk first."""
    bad = tmp_path / "view.png"
    bad.write_bytes(damage(_png_bytes()))
    r = subprocess.run([sys.executable, "-m", "iimdepth", "info", str(bad)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [r.stderr.strip()], r.stderr  # one line: no libpng, no [ERROR]
    assert r.stderr.startswith(f"iimdepth: error: {bad}: {words}"), r.stderr


def test_an_intact_png_and_a_jpeg_with_bytes_after_its_end_still_read(tmp_path):
    import cv2

    from iimdepth.io.images import read_raw

    png = tmp_path / "a.png"
    png.write_bytes(_png_bytes())
    assert read_raw(png).shape == (64, 48, 3)
    img = (np.random.default_rng(1).random((40, 40, 3)) * 255).astype(np.uint8)
    jpg = tmp_path / "a.jpg"
    jpg.write_bytes(cv2.imencode(".jpg", img)[1].tobytes() + b"trailer some cameras append")
    assert read_raw(jpg).shape == (40, 40, 3)
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(cv2.imencode(".jpg", img)[1].tobytes()[:300])
    from iimdepth.errors import InputError

    with pytest.raises(InputError, match="a JPEG cut short"):
        read_raw(cut)
