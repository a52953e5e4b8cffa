"""`iimdepth decode` end to end: outputs on a simulated capture; user errors exit 2 and write nothing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from iimdepth.cli import cli
from iimdepth.iim.simulate import simulate_capture
from iimdepth.io.capture import write_capture
from iimdepth.io.hci import read_hci
from iimdepth.io.images import read_image, write_image
from iimdepth.lightfield import LightField


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    rng = np.random.default_rng(0)
    from scipy import ndimage as ndi

    base = ndi.gaussian_filter(rng.random((30, 30, 1)), (1.2, 1.2, 0)).astype(np.float32)
    base = (base - base.min()) / np.ptp(base)
    lf = LightField(np.ascontiguousarray(np.broadcast_to(base, (11, 11, 30, 30, 1))))
    cap = simulate_capture(lf, pitch=11.3, rotation_deg=0.3, vignetting=0.6, seed=1)
    return write_capture(cap, tmp_path_factory.mktemp("cap") / "capture")


def _run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def _eia_alone(capture_dir, tmp_path) -> Path:
    """The capture's EIA image in a folder of its own: an image beside its white and dark frames is decoded
    with them (as run does), so a decode without them needs the image alone."""
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "eia.png").write_bytes((capture_dir / "eia.png").read_bytes())
    return alone / "eia.png"


def test_decode_writes_views_lattice_sheet_overlay(capture_dir, tmp_path):
    out = tmp_path / "out"
    r = _run("decode", capture_dir, "--out", out)
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir()) == [
        "contact_sheet.png", "decode.json", "lattice.json", "lens_overlay.png", "views"]
    lat = json.loads((out / "lattice.json").read_text())
    assert abs(lat["pitch_x"] - 11.3) < 0.01 and abs(lat["rotation_deg"] - 0.3) < 0.01
    summary = json.loads((out / "decode.json").read_text())
    n = summary["roi_views"]
    lf = read_hci(out / "views")
    assert lf.grid == (n, n) and lf.size == (30, 30)
    assert read_image(out / "lens_overlay.png").shape[-1] == 3
    r = _run("decode", capture_dir, "--out", out)  # refuses to overwrite
    assert r.exit_code == 2 and "already exists" in r.output
    r = _run("decode", capture_dir, "--out", out, "--overwrite", "--all-views", "--views", "9")
    assert r.exit_code == 0, r.output
    assert read_hci(out / "views").grid == (9, 9)
    # calibrate once, decode again with the saved lattice
    again = tmp_path / "again"
    r = _run("decode", _eia_alone(capture_dir, tmp_path), "--lattice", out / "lattice.json", "--out", again,
             "--no-balance")
    assert r.exit_code == 0, r.output
    assert json.loads((again / "lattice.json").read_text())["offset"] == lat["offset"]
    assert not json.loads((again / "decode.json").read_text())["flat_field"]
    again_summary = json.loads((again / "decode.json").read_text())
    assert not again_summary["balanced"]
    # what was asked for and where the lattice came from are recorded (audit 2026-12-23: nowhere)
    assert again_summary["lattice_source"] == str((out / "lattice.json").resolve())
    assert again_summary["options"]["balance"] == "off" and again_summary["options"]["roi_threshold"] == 0.5
    assert Path(again_summary["frames"]["eia"]).is_absolute()
    assert _run("decode", capture_dir, "--out", tmp_path / "x", "--no-balance", "--balance", "on").exit_code == 2


def test_decode_balances_as_run_does(capture_dir, tmp_path):
    """`--balance auto` (the default of decode and run): only a capture without a white frame is balanced,
    so `run` on decode's views reads the views `run` reads from the capture."""
    from pathlib import Path

    from iimdepth.pipeline import RunSettings, _load_capture

    with_white, without = tmp_path / "w", tmp_path / "n"
    assert _run("decode", capture_dir, "--out", with_white, "--bits", "16").exit_code == 0
    assert _run("decode", _eia_alone(capture_dir, tmp_path), "--out", without).exit_code == 0
    assert json.loads((with_white / "decode.json").read_text())["balanced"] is False
    assert json.loads((without / "decode.json").read_text())["balanced"] is True
    ran = _load_capture(Path(capture_dir), RunSettings(progress=False)).lightfield  # what run reads
    decoded = read_hci(with_white / "views")
    assert ran.grid == decoded.grid and np.abs(ran.views - decoded.views).max() < 1e-4  # 16-bit PNG steps
    on = tmp_path / "on"
    assert _run("decode", capture_dir, "--out", on, "--balance", "on").exit_code == 0
    assert json.loads((on / "decode.json").read_text())["balanced"] is True


def test_decode_user_errors_write_nothing(capture_dir, tmp_path):
    eia = read_image(capture_dir / "eia.png")
    write_image(tmp_path / "small_white.png", eia[:-5], bits=16)
    (tmp_path / "elsewhere").mkdir()  # not beside small_white.png, which it would take for its white frame
    write_image(tmp_path / "elsewhere" / "noise.png", np.random.default_rng(0).random((200, 200)), bits=16)
    cases = [
        (("--white", tmp_path / "small_white.png"), "white frame is"),
        (("--pitch", "2"), "below the smallest"),
        (("--pitch", "5000"), "too large"),
        (("--lattice", tmp_path / "nope.json"), "no such lattice file"),
        (("--white-level", "-3"), "white_level (--white-level) must be a positive"),
    ]
    for extra, msg in cases:
        out = tmp_path / "o"
        r = _run("decode", capture_dir, *extra, "--out", out)
        assert r.exit_code == 2 and msg in r.output, r.output
        assert not out.exists()
    out = tmp_path / "o"
    r = _run("decode", tmp_path / "elsewhere" / "noise.png", "--out", out)
    assert r.exit_code == 2 and "lattice" in r.output
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["elsewhere", "small_white.png"]


def _frames(tmp_path, eia_value):
    """A simulated 8-bit capture's white frame beside an EIA of one constant value (all black / saturated)."""
    rng = np.random.default_rng(0)
    cap = simulate_capture(LightField(rng.random((9, 9, 20, 20, 1)).astype(np.float32)), bits=8, seed=0)
    write_image(tmp_path / "eia.png", np.full(cap.eia.shape, eia_value, np.uint8))
    write_image(tmp_path / "white.png", np.clip(cap.white, 0, 255).astype(np.uint8))
    return tmp_path / "eia.png", tmp_path / "white.png"


def _cli_process(*args):
    import os
    import subprocess
    import sys
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "src"
    env = dict(os.environ, PYTHONPATH=str(src))
    return subprocess.run([sys.executable, "-m", "iimdepth", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=300)


def test_black_capture_is_refused_naming_the_file(tmp_path):
    """An all-black EIA gave a constant disparity and exit 0; it holds no signal to estimate from."""
    eia, white = _frames(tmp_path, 0)
    r = _cli_process("decode", eia, "--white", white, "--out", tmp_path / "out")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    errors = [line for line in r.stderr.splitlines() if "error" in line]
    assert errors == [f"iimdepth: error: {eia}: the capture holds no signal (every pixel is zero); check the "
                      "exposure, the illumination and the dark frame"]
    assert not (tmp_path / "out").exists()


def test_saturated_capture_warns_in_one_line_naming_the_file(tmp_path):
    """Python's warning format (file:line: CaptureWarning, then the source line) became one line."""
    eia, white = _frames(tmp_path, 255)
    r = _cli_process("decode", eia, "--white", white, "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    warn = [line for line in r.stderr.splitlines() if "warning" in line.lower()]
    assert warn == [f"iimdepth: warning: {eia}: 400 of 400 lenses have more than 1% of their pixels at full scale "
                    "(255); their views are clipped (reduce the exposure)"]
    assert "warnings.warn" not in r.stderr and "CaptureWarning" not in r.stderr


@pytest.mark.parametrize("args, words", [(["--views", "2"], "only 1x1 usable views per lens: too few for depth"),
                                         (["--roi-threshold", "1"], "only 1x1 usable views per lens")])
def test_decode_says_when_its_views_cannot_give_depth(tmp_path, args, words):
    """decode --views 2 or a strict --roi-threshold wrote 1x1 usable views with 'star interval 0' and exit 0;
    the run on them failed. It still writes them, and says so."""
    from click.testing import CliRunner

    from iimdepth.cli import cli
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.io.capture import write_capture
    from iimdepth.synth import generate

    lf = generate(3, size=24, views=9, family="specimen", disparity_range=(-1.0, 1.0), supersample=1)
    cap = write_capture(simulate_capture(lf, seed=3), tmp_path / "capture")
    from iimdepth.errors import InputWarning

    with pytest.warns(InputWarning, match=words):
        r = CliRunner().invoke(cli, ["decode", str(cap), "--out", str(tmp_path / "o"), "--quiet", *args])
    assert r.exit_code == 0, r.output
    assert "usable 1x1, no star of 9 views fits" in r.stderr
    # info on the record it wrote says it in the same words (one phrase for both: iim.decode.describe_star)
    info = CliRunner().invoke(cli, ["info", str(tmp_path / "o" / "decode.json")])
    assert info.exit_code == 0, info.output
    assert "1x1 usable, no star of 9 views fits" in info.output
