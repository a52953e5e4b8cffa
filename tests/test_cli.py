"""The command line as a user meets it: help, version, info, and user errors as one message, exit 2."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import iimdepth
from iimdepth.io.pfm import write_pfm

SRC = Path(__file__).resolve().parents[1] / "src"


def run_cli(*args, cwd=None, env_extra=None):
    env = dict(os.environ, PYTHONPATH=str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", ""), **(env_extra or {}))
    return subprocess.run([sys.executable, "-m", "iimdepth", *map(str, args)], capture_output=True,
                          text=True, env=env, cwd=cwd, timeout=120)


def test_help_lists_info():
    r = run_cli("--help")
    assert r.returncode == 0
    assert "info" in r.stdout


def test_version():
    r = run_cli("--version")
    assert r.returncode == 0 and iimdepth.__version__ in r.stdout


def test_info_on_hci_scene(antinous_dir):
    r = run_cli("info", antinous_dir)
    assert r.returncode == 0, r.stderr
    assert "views: 9 x 9" in r.stdout
    assert "view size: 512 x 512 px, 3 channel(s)" in r.stdout
    assert "GT disparity: -3.131 .. 2.689" in r.stdout
    assert "baseline_mm=100.0" in r.stdout


def test_info_on_a_grid_too_small_for_the_star_names_the_star_that_fits(tmp_path):
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    folder = write_hci(generate(1, size=16, views=5, supersample=1), tmp_path / "s5")
    r = run_cli("info", folder)
    assert r.returncode == 0, r.stderr
    assert "9 views per direction do not fit a 5x5 view grid; --views 5" in r.stdout


def test_info_on_pfm(tmp_path):
    write_pfm(tmp_path / "d.pfm", np.arange(6, dtype=np.float32).reshape(2, 3))
    r = run_cli("info", tmp_path / "d.pfm")
    assert r.returncode == 0 and "shape (2, 3)" in r.stdout and "0 .. 5" in r.stdout and "NaN" not in r.stdout
    write_pfm(tmp_path / "n.pfm", np.array([[1.0, np.nan, np.inf]], np.float32))
    r = run_cli("info", tmp_path / "n.pfm")
    assert r.returncode == 0 and "1 .. 1 (mean 1; 2 of 3 values NaN or infinite)" in r.stdout


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: p / "missing", "no such file or folder"),
        (lambda p: (p / "empty").mkdir() or p / "empty", "empty folder"),
        (lambda p: (p / "bad.pfm").write_bytes(b"Pf\n100000 100000\n-1.0\n") and p / "bad.pfm", "truncated PFM"),
    ],
)
def test_user_errors_exit_2_without_traceback(tmp_path, make, message):
    r = run_cli("info", make(tmp_path))
    assert r.returncode == 2
    assert message in r.stderr
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0  # one line


@pytest.mark.parametrize("command", ["run", "predict", "evaluate", "decode", "train"])
def test_an_empty_out_is_refused(tmp_path, monkeypatch, command):
    # an unset shell variable (--out "$OUT") would otherwise write into the current folder
    from click.testing import CliRunner

    from iimdepth.cli import cli

    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(cli, [command, str(tmp_path / "in"), "--out", " "])
    assert r.exit_code == 2 and "an empty path; name the output folder" in r.output
    assert list(tmp_path.iterdir()) == []


def test_unknown_subcommand_is_a_usage_error():
    r = run_cli("frobnicate")
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_hci_folder_errors_reach_the_user_as_one_line(tmp_path):
    from iimdepth import LightField
    from iimdepth.io.hci import write_hci

    params = {"intrinsics": {"focal_length_mm": 100.0, "sensor_size_mm": 35.0},
              "extrinsics": {"baseline_mm": 100.0, "focus_distance_m": 7.0}}
    write_hci(LightField(np.zeros((3, 3, 4, 4, 3), np.float32), meta={"params": params}), tmp_path / "s")
    (tmp_path / "s" / "input_Cam007.png").unlink()
    r = run_cli("info", tmp_path / "s")
    assert r.returncode == 2 and "input_Cam007.png" in r.stderr and "Traceback" not in r.stderr


def test_info_on_a_raw_capture_folder_names_its_frames(tmp_path):
    from iimdepth.io.images import write_image

    rng = np.random.default_rng(1)
    write_image(tmp_path / "light_field.png", rng.integers(0, 60000, (20, 30), dtype=np.uint16))
    write_image(tmp_path / "radiometry_frame.png", rng.integers(30000, 60000, (20, 30), dtype=np.uint16))
    r = run_cli("info", tmp_path)
    assert r.returncode == 0, r.stderr
    assert "raw capture (EIA), 30 x 20 px, 1 channel(s), full scale 65535" in r.stdout
    assert "white frame: " in r.stdout and "radiometry_frame.png" in r.stdout and "dark frame: none" in r.stdout


def test_predict_on_a_capture_and_decode_on_views_say_which_command_fits(tmp_path):
    from iimdepth.io.hci import write_hci
    from iimdepth.io.images import write_image
    from iimdepth.synth import generate

    cap = tmp_path / "capture"
    cap.mkdir()
    rng = np.random.default_rng(2)
    write_image(cap / "light_field.png", rng.integers(0, 60000, (40, 40), dtype=np.uint16))
    write_image(cap / "white.png", rng.integers(30000, 60000, (40, 40), dtype=np.uint16))
    r = run_cli("predict", cap, "--out", tmp_path / "p")
    assert r.returncode == 2 and "a raw EIA capture, not light-field views" in r.stderr and "iimdepth run" in r.stderr
    r = run_cli("predict", cap / "light_field.png", "--out", tmp_path / "p")  # one image: said so
    assert r.returncode == 2 and "one image, which iimdepth reads as a raw EIA capture" in r.stderr
    views = write_hci(generate(1, size=24, views=9), tmp_path / "views")
    r = run_cli("decode", views, "--out", tmp_path / "d")
    assert r.returncode == 2 and "already decoded" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "p").exists() and not (tmp_path / "d").exists()


def test_info_on_weights_prints_the_parameter_count(tmp_path):
    """Every shipped network's weights name their model, parameter count and training record."""
    weights = SRC / "iimdepth" / "models" / "weights"
    r = run_cli("info", weights / "epinet.safetensors")
    assert r.returncode == 0, r.stderr
    assert "model 'epinet'" in r.stdout and "trainable parameters: 5,118,681" in r.stdout  # the paper: ~5.1 M
    assert "trained: config configs/epinet.toml" in r.stdout
    (tmp_path / "bad.safetensors").write_bytes(b"not weights")
    r = run_cli("info", tmp_path / "bad.safetensors")
    assert r.returncode == 2 and "safetensors" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("info", weights / "refiner_capture.safetensors")  # not a star network: the refiner of refined-cv
    assert r.returncode == 0, r.stderr
    assert "model 'refiner'" in r.stdout and "trainable parameters: 54,638" in r.stdout
    assert "refines: cost-volume estimates" in r.stdout and "validation (8 scenes)" in r.stdout


def test_info_without_path_prints_the_compute_path():
    """`iimdepth info` alone: version, device, precision and ISA the networks use here."""
    import torch

    res = run_cli("info")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines[0].startswith("iimdepth ")
    assert lines[1].startswith("compute: cpu, ") and f"ISA {torch.backends.cpu.get_cpu_capability()}" in lines[1]
    forced = run_cli("info", env_extra={"IIMDEPTH_FP32": "1"})
    assert "compute: cpu, fp32," in forced.stdout and "IIMDEPTH_FP32" in forced.stdout
    # which shipped network "auto" takes, and on the fp32 path the hint to the slim one
    from iimdepth.models.inference import SLIM_FOR_FP32_CPUS

    assert f"network weights: cnn3d2d{'_slim' if SLIM_FOR_FP32_CPUS else ''}.safetensors" in forced.stdout
    assert "--weights slim" in forced.stdout or SLIM_FOR_FP32_CPUS


def test_info_on_what_run_writes(tmp_path):
    """A result folder is described by its record (not as a batch of its PNGs); its cloud, its scaled
    16-bit map and its metrics.json too; a report.html is refused naming what info describes."""
    from iimdepth.io.hci import write_hci
    from iimdepth.pipeline import RunSettings, run
    from iimdepth.synth import generate

    scene = write_hci(generate(2, size=40, views=9, supersample=1), tmp_path / "scene")
    out = run(scene, tmp_path / "out", RunSettings(method="epi-st", wmf=False, densify_levels=1, render_size=64,
                                                   progress=False)).out_dir
    r = run_cli("info", out)
    assert r.returncode == 0 and "result folder of an iimdepth run" in r.stdout and "method epi-st" in r.stdout
    r = run_cli("info", out / "cloud.ply")
    assert r.returncode == 0 and "PLY point cloud, 1,600 points" in r.stdout
    r = run_cli("info", out / "disparity.png")
    assert r.returncode == 0 and "16-bit PNG map with its scale" in r.stdout
    r = run_cli("info", out / "report.html")
    assert r.returncode == 2 and "does not describe .html files" in r.stderr


def test_info_counts_a_series_as_run_does(tmp_path):
    """Two EIAs beside one white frame: two inputs sharing that frame, as run_batch counts them."""
    from iimdepth.io.images import write_image

    img = np.random.default_rng(0).uniform(0.2, 0.8, (64, 64)).astype(np.float32)
    for name in ("eia.png", "eia2.png", "white.png"):
        write_image(tmp_path / name, img)
    r = run_cli("info", tmp_path)
    assert r.returncode == 0, r.stderr
    assert "a folder of 2 inputs" in r.stdout and "shared by its images: white.png" in r.stdout


def test_the_package_offers_its_entry_points_lazily():
    """``import iimdepth`` stays light (no torch, no OpenCV), and iimdepth.run / read_lightfield /
    get_method / weighted_median are there on first use; a LightField prints its shape, not its arrays."""
    code = ("import sys, iimdepth; light = 'torch' not in sys.modules and 'cv2' not in sys.modules; "
            "names = all(n in dir(iimdepth) for n in ('run', 'RunSettings', 'read_lightfield', 'get_method')); "
            "import numpy as np; lf = iimdepth.LightField(np.zeros((3, 3, 4, 5, 1), np.float32)); "
            "print(light, names, callable(iimdepth.run), repr(lf))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(SRC)))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "True True True LightField(3x3 views of 4x5 px, 1 channel(s))"


def test_info_names_a_view_grid_in_an_unknown_naming_and_reads_it_with_pattern(tmp_path):
    from click.testing import CliRunner

    from iimdepth.cli import cli
    from iimdepth.io.images import write_image

    for v in range(3):
        for u in range(4):
            write_image(tmp_path / f"img-{v}-{u}.png", np.full((6, 8), 0.1 * (v + u), np.float32))
    r = CliRunner().invoke(cli, ["info", str(tmp_path)])
    assert r.exit_code == 0 and "form a 3x4 view grid" in r.output and "--pattern 'img-{v}-{u}.png'" in r.output
    r = CliRunner().invoke(cli, ["info", str(tmp_path), "--pattern", "img-{v}-{u}.png"])
    assert r.exit_code == 0 and "views: 3 x 4" in r.output


def test_ctrl_c_exits_130_without_the_interpreter_teardown(tmp_path):
    # an interrupted tiled inference aborted in the teardown (134) in 2 of 13 trials; main leaves with
    # os._exit(130) once the command has cleaned up (atexit handlers do not run: the marker stays absent)
    code = (
        "import atexit, sys, click\n"
        "from iimdepth import cli\n"
        f"atexit.register(lambda: open({str(tmp_path / 'teardown')!r}, 'w').close())\n"
        "@cli.cli.command('interrupt-me')\n"
        "def _c():\n"
        "    raise KeyboardInterrupt\n"
        "cli.main(['interrupt-me'])\n"
    )
    env = dict(os.environ, PYTHONPATH=str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 130 and "iimdepth: interrupted" in r.stderr
    assert not (tmp_path / "teardown").exists()


def test_info_describes_decodes_lattice_and_record(tmp_path):
    """`info lattice.json` / `decode.json` were refused as unknown .json files (audit 2026-12-23)."""
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.io.capture import write_capture
    from iimdepth.synth import generate

    cap = write_capture(simulate_capture(generate(0, size=32, views=9), seed=0), tmp_path / "cap")
    assert run_cli("decode", cap, "--quiet", "--out", tmp_path / "d").returncode == 0
    r = run_cli("info", tmp_path / "d" / "lattice.json")
    assert r.returncode == 0 and "lens lattice (iimdepth decode" in r.stdout and "pitch 9.000 x 9.000 px" in r.stdout
    r = run_cli("info", tmp_path / "d" / "decode.json")
    assert r.returncode == 0 and "9x9 views per lens" in r.stdout and "flat field yes" in r.stdout, r.stdout
    (tmp_path / "x.json").write_text("{}")
    r = run_cli("info", tmp_path / "x.json")
    assert r.returncode == 2 and "does not describe .json files" in r.stderr


def test_running_out_of_memory_is_one_line_and_exit_1(tmp_path, monkeypatch):
    """A MemoryError where an input is allocated (numpy's 'Unable to allocate 37.3 GiB ...') is said in one
    line with what to do, not as a traceback."""
    from click.testing import CliRunner

    import iimdepth.commands.info as info
    from iimdepth.cli import cli

    def too_large(path, pattern):
        raise MemoryError("Unable to allocate 37.3 GiB for an array with shape (100000, 100000) and data type float32")

    monkeypatch.setattr(info, "describe", too_large)
    (tmp_path / "x.png").write_bytes(b"")
    r = CliRunner().invoke(cli, ["info", str(tmp_path / "x.png")])
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert r.stderr.strip() == ("iimdepth: error: out of memory (Unable to allocate 37.3 GiB for an array with shape "
                                "(100000, 100000) and data type float32): the input is too large for this machine; "
                                "crop or bin it, or use a machine with more memory")
