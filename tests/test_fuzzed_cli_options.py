"""Option values, hand-edited files and Python API arguments a fuzzer of the commands' options found
unguarded: each is refused in one line naming the option or file (exit 2, no traceback, nothing written),
or, through the Python API, as an `InputError`, never a TypeError, an OpenCV assertion or a silent
misreading. The cases the battery of `tests/test_hostile_inputs.py` and the record readers of
`tests/test_fuzzed_records.py` cover are not repeated here.

The inputs are tiny (a 24 px, 9x9-view synthetic scene built once); the commands run in process through
click's CliRunner.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from iimdepth.cli import cli
from iimdepth.errors import InputError


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    lf = generate(0, size=24, views=9, disparity_range=(-1.0, 1.0), supersample=1)
    return write_hci(lf, tmp_path_factory.mktemp("inputs") / "scene")


def _state(p: Path):
    """A path's content (None absent, a digest for a file, {name: digest} for a folder)."""
    if not p.exists():
        return None
    if p.is_file():
        return hashlib.md5(p.read_bytes()).hexdigest()
    return {str(q.relative_to(p)): hashlib.md5(q.read_bytes()).hexdigest() for q in sorted(p.rglob("*"))
            if q.is_file()}


def _refused(argv: list, words: str, watched: list[Path]) -> str:
    """Run the CLI on `argv`: exit 2, one error line holding `words`, no traceback, `watched` unchanged."""
    before = {p: _state(p) for p in watched}
    r = CliRunner().invoke(cli, [str(a) for a in argv])
    assert r.exception is None or isinstance(r.exception, SystemExit), (argv, r.exception)
    assert r.exit_code == 2, (argv, r.output)
    assert "Traceback" not in r.output
    errors = [line for line in r.stderr.splitlines() if line.startswith("iimdepth: error:")]
    assert len(errors) == 1, r.stderr
    assert r.stderr[r.stderr.index("iimdepth: error:"):].rstrip("\n").count("\n") == 0, r.stderr
    assert words in errors[0], errors[0]
    for p, state in before.items():
        assert _state(p) == state, p
    return errors[0]


def _run(scene: Path, out: Path, *extra) -> list:
    return ["run", scene, "--method", "cost-volume", "-o", "n_labels=15", "--quiet", "--out", out, *extra]


# -- optics files ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("text, words", [
    ('kind = ["iim"]\n', "unknown optics kind ['iim']"),
    ("kind = {a = 1}\n", "unknown optics kind {'a': 1}"),
    ('kind = "pixels"\nname = 5\n', "optics field name must be a string, got 5"),
    ('kind = "pixels"\nname = [1, 2]\n', "optics field name must be a string"),
    ('kind = "camera-grid"\nbaseline_mm = 1\nfocal_length_mm = 1\nsensor_size_mm = 1\nwidth_px = 24.5\n'
     'focus_distance_m = 1\n', "width_px must be a whole number of pixels, got 24.5"),
], ids=["kind-a-list", "kind-a-table", "name-a-number", "name-a-list", "width-fractional"])
def test_an_optics_file_with_a_kind_or_name_of_another_type_is_refused(text, words, scene, tmp_path):
    """`kind = ["iim"]` (or a table) was looked up in a dict: "TypeError: unhashable type: 'list'", a
    traceback, exit 1. A `name` of 5 or [1, 2] and a camera grid `width_px = 24.5` were taken as they were
    (the run finished, the width cut to 24 in the depth)."""
    optics = tmp_path / "optics.toml"
    optics.write_text(text)
    _refused(_run(scene, tmp_path / "out", "--optics", optics), words, [scene, tmp_path / "out", optics])


def test_an_empty_optics_is_refused_not_ignored(scene, tmp_path):
    """`--optics ""` (an unset shell variable) was taken as no --optics: the run finished with the optics
    found beside the input, exit 0, as if the user had not asked for any."""
    _refused(_run(scene, tmp_path / "out", "--optics", ""), "optics (--optics) is an empty string",
             [scene, tmp_path / "out"])


# -- method options --------------------------------------------------------------------------------------


@pytest.mark.parametrize("option, words", [
    ("arm_radius=-3", "arm_radius must be a non-negative integer, got -3"),
    ("arm_radius=2.5", "arm_radius must be a non-negative integer, got 2.5"),
    ("radius=true", "radius must be a non-negative integer, got True"),
], ids=["arm-negative", "arm-fractional", "radius-true"])
def test_a_cost_volume_option_out_of_kind_is_refused_before_work(option, words, scene, tmp_path):
    """`-o arm_radius=-3` (or 2.5) reached cv2.blur: "OpenCV ... Assertion failed ksize.width > 0", a
    traceback, exit 1; `radius=true` was a bool taken as a count and failed in createGuidedFilter."""
    _refused(_run(scene, tmp_path / "out", "-o", option), words, [scene, tmp_path / "out"])


@pytest.mark.parametrize("option, words", [
    ("occlusion-cv.eps=-1", "eps must be a number >= 0, got -1"),
    ("occlusion-cv.residual_labels=2.5", "residual_labels must be a non-negative integer, got 2.5"),
    ("occlusion-cv.sgm_p2='x'", "option sgm_p2 must be a finite number, got 'x'"),
    ("occlusion-cv.confidence_gap=[1, 2]", "option confidence_gap must be a finite number, got (1, 2)"),
    ("epi-st.inner_sigma=true", "option inner_sigma must be a finite number, got True"),
], ids=["eps-negative", "residual-labels-fractional", "sgm-p2-text", "gap-a-list", "sigma-true"])
def test_an_evaluate_option_out_of_kind_is_refused_by_method_and_key(option, words, scene, tmp_path):
    """These reached OpenCV or numpy when the method ran (a guided filter's assertion on eps < 0,
    "'float' object cannot be interpreted as an integer", "'>' not supported between 'str' and 'int'",
    a broadcast error, GaussianBlur refusing a bool): tracebacks, exit 1."""
    method = option.split(".")[0]
    msg = _refused(["evaluate", scene, "--methods", method, "--option", option, "--border", "0", "--no-wmf",
                    "--no-figures", "--quiet", "--out", tmp_path / "out"], words, [scene, tmp_path / "out"])
    assert f"--option {method}." in msg


@pytest.mark.parametrize("name, options", [
    ("cost-volume", {"arm_radius": "x"}),
    ("cost-volume", {"eps": float("inf")}),
    ("occlusion-cv", {"fill_confidence": "x"}),
    ("occlusion-cv", {"sgm_p1": np.float64("nan")}),
    ("occlusion-cv", {"residual_labels": True}),
    ("epi-st", {"select_sigma": True}),
])
def test_get_method_refuses_a_number_option_that_is_not_a_finite_number(name, options):
    """Options whose default is a number took text, lists, booleans and NaN; the method failed on them
    later, deep in OpenCV or numpy, with no word of the option."""
    from iimdepth.methods import get_method

    with pytest.raises(InputError, match=next(iter(options))):
        get_method(name, **options)


def test_get_method_still_takes_numpy_numbers_and_ints_for_floats():
    from iimdepth.methods import get_method

    m = get_method("cost-volume", n_labels=15, eps=np.float64(1e-3), truncation=1, arm_radius=0)
    assert (m.n_labels, m.arm_radius) == (15, 0)
    m = get_method("occlusion-cv", eps=np.float32(1e-3), refine_eps=0, sgm_p1=np.int64(0), residual_labels=0)
    assert m.residual_labels == 0


def test_get_method_with_a_list_for_a_name_is_an_input_error():
    """`get_method(["cost-volume"])` was looked up in the registry: "TypeError: unhashable type: 'list'"."""
    from iimdepth.methods import get_method

    with pytest.raises(InputError, match="unknown method"):
        get_method(["cost-volume"])


# -- info on hand-edited metrics.json and PLY files ------------------------------------------------------

_METRICS = {"status": "complete", "input": {"path": "x", "kind": "views"}, "method": {"name": "cost-volume"},
            "depth": {"min": 1.0, "max": 2.0, "unit": "m"}, "consistency": {"heldout_views_mae": 0.01},
            "ground_truth": {"raw": {"mse_x100": 1.5}}}


@pytest.mark.parametrize("edit, words", [
    ({"input": "x"}, "input: not a JSON object"),
    ({"method": [1]}, "method: not a JSON object"),
    ({"depth": None}, "depth: not a JSON object"),
    ({"consistency": [1]}, "consistency: not a JSON object"),
    ({"ground_truth": [1]}, "ground_truth: not a JSON object"),
    ({"ground_truth": {"raw": [1, 2]}}, "ground_truth.raw: not a JSON object"),
], ids=["input-text", "method-list", "depth-null", "consistency-list", "gt-list", "gt-raw-list"])
def test_info_names_the_part_of_a_hand_edited_metrics_json(edit, words, tmp_path):
    """A metrics.json whose input, method, depth, consistency or ground_truth was not an object gave
    "AttributeError: 'str' object has no attribute 'get'" (and the like), a traceback, exit 1, for the
    file and for the result folder holding it."""
    (tmp_path / "res").mkdir()
    path = tmp_path / "res" / "metrics.json"
    path.write_text(json.dumps({**_METRICS, **edit}))
    _refused(["info", path], f"metrics.json: not the metrics.json of an iimdepth run ({words})", [path])
    _refused(["info", path.parent], words, [path])


def test_info_shows_figures_of_a_metrics_json_that_are_text_as_text(tmp_path):
    """A held-out MAE or GT figure edited into text ("low") failed in its number format: "ValueError:
    Unknown format code 'f' for object of type 'str'"."""
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps({**_METRICS, "consistency": {"heldout_views_mae": "low"},
                                "ground_truth": {"raw": {"mse_x100": "big", "badpix": 10**400}}}))
    r = CliRunner().invoke(cli, ["info", str(path)])
    assert r.exit_code == 0, r.output
    assert "held-out views MAE: low" in r.stdout and "mse_x100 big" in r.stdout


_PLY = "ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"


@pytest.mark.parametrize("data, words", [
    (_PLY.format(n=-1) + "1 2 3\n4 5 6\n", "a negative count"),
    (_PLY.format(n=-2).replace("ascii", "binary_little_endian") + "x" * 24, "a negative count"),
    (_PLY.format(n=2).replace("format ascii 1.0", "format") + "1 2 3\n4 5 6\n", "unsupported PLY format ''"),
    (_PLY.format(n=2) + "a b c\nd e f\n", "ASCII PLY vertices unreadable (could not convert string 'a'"),
    (_PLY.format(n=2) + "1 2 3\n4 5\n", "ASCII PLY vertices unreadable"),
    (_PLY.format(n=2).encode() + b"1 2 3\n\xff 5 6\n", "ASCII PLY vertices unreadable"),
    (_PLY.format(n=2) + "1 2\n3 4\n", "have 2 values each, the header declares 3 properties"),
    (_PLY.format(n=0).rstrip("\n"), "nothing after 'end_header'"),
], ids=["ascii-negative-count", "binary-negative-count", "bare-format", "words", "ragged", "not-ascii",
        "too-few-columns", "no-newline-after-header"])
def test_info_refuses_a_damaged_ply_in_one_line(data, words, tmp_path):
    """A negative vertex count was read as "all there is" (numpy's count=-1): info described the cloud as
    if whole. A bare `format` line raised IndexError; words, ragged rows or non-ASCII bytes in an ASCII
    body reached np.loadtxt's ValueError / UnicodeDecodeError; too few columns an IndexError; a header
    ending the file without its newline "ValueError: subsection not found": tracebacks, exit 1."""
    path = tmp_path / "cloud.ply"
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    _refused(["info", path], words, [path])


def test_an_ascii_ply_without_vertices_reads_without_numpys_warning(tmp_path):
    """`element vertex 0` in ASCII: np.loadtxt warned "input contained no data" (Python's format, not one
    iimdepth line) and the columns of the empty table raised IndexError."""
    from iimdepth.io.ply import read_ply

    path = tmp_path / "empty.ply"
    path.write_text(_PLY.format(n=0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(read_ply(path)) == 0
    path.write_text(_PLY.format(n=2) + "1 2 3\n4 5 6\n")
    assert read_ply(path).points.tolist() == [[1, 2, 3], [4, 5, 6]]


# -- the Python API -------------------------------------------------------------------------------------


def test_pipeline_run_with_no_paths_is_an_input_error(scene, tmp_path):
    """`run(5, out)` and `run(scene, None)` failed in os.fspath with a TypeError; method_options with a
    number for a name reached the factory as "keywords must be strings"."""
    from iimdepth.pipeline import RunSettings, run

    settings = RunSettings(method="epi-st", progress=False)
    with pytest.raises(InputError, match="input_path must be a path"):
        run(5, tmp_path / "o", settings)
    with pytest.raises(InputError, match="out_dir must be a path"):
        run(scene, None, settings)
    with pytest.raises(InputError, match="option names must be strings, got 1"):
        RunSettings(method="cost-volume", method_options={1: 2})
    with pytest.raises(InputError, match=r"method \(--method\) is an empty string"):
        RunSettings(method="")
    assert not (tmp_path / "o").exists()


def test_evaluate_refuses_one_string_and_options_that_are_not_dicts(scene):
    """A single path for `scenes` was read letter by letter ("t: no such scene folder"), a single method
    name too ("unknown method 'e'"); `wmf_options=[1]` and `method_options=[1]` (or a list for a method's
    options) failed with a TypeError / AttributeError."""
    from iimdepth.evaluate import evaluate

    kw = {"progress": False, "border": 0, "wmf": False}
    with pytest.raises(InputError, match="scenes must be a list of paths"):
        evaluate(str(scene), ["epi-st"], **kw)
    with pytest.raises(InputError, match="methods must be a list of names"):
        evaluate([scene], "epi-st", **kw)
    with pytest.raises(InputError, match="wmf_options must be a dict"):
        evaluate([scene], ["epi-st"], wmf_options=[1], **kw)
    with pytest.raises(InputError, match="method_options must be a dict"):
        evaluate([scene], ["epi-st"], method_options=[1], **kw)
    with pytest.raises(InputError, match=r"method_options\['epi-st'\] must be a dict"):
        evaluate([scene], ["epi-st"], method_options={"epi-st": [1]}, **kw)


def test_evaluate_takes_its_scenes_from_a_generator(scene):
    """`scenes` is an iterable, but it was read twice: a generator's scenes were used up by the first
    reading, and evaluate said "no scene given"."""
    from iimdepth.evaluate import evaluate

    ev = evaluate((s for s in [scene]), ["epi-st"], progress=False, border=0, wmf=False)
    assert [r.method for r in ev.rows if r.method == "epi-st"] == ["epi-st"]


def test_a_fractional_image_width_in_parameters_cfg_is_refused_not_cut(scene, tmp_path):
    """image_resolution_x_px = 24.5 went through int() to 24 (the depth scale of a sensor 24 px wide) with
    only the size-mismatch warning; a whole 24.0 is still the count 24."""
    import shutil

    copy = tmp_path / "scene"
    shutil.copytree(scene, copy)
    cfg = copy / "parameters.cfg"
    text = cfg.read_text()
    assert "image_resolution_x_px = 24" in text
    cfg.write_text(text.replace("image_resolution_x_px = 24", "image_resolution_x_px = 24.5"))
    _refused(_run(copy, tmp_path / "o"), "parameters.cfg: image_resolution_x_px must be a whole number of "
             "pixels, got 24.5", [copy])
    from iimdepth.optics import optics_from_hci_params

    params = {"intrinsics": {"focal_length_mm": 100.0, "sensor_size_mm": 35.0, "image_resolution_x_px": 24.0},
              "extrinsics": {"baseline_mm": 1.0, "focus_distance_m": 1.0}}
    assert optics_from_hci_params(params).width_px == 24 and isinstance(optics_from_hci_params(params).width_px, int)


@pytest.mark.parametrize("name", ["cost-volume", "occlusion-cv", "epi-st"])
def test_a_search_range_beyond_any_light_field_is_refused(name):
    """-o disparity_range=[-1e300,1e300] ran to exit 0 with every pixel at the middle label and no warning."""
    from iimdepth.methods import get_method

    with pytest.raises(InputError, match=r"disparity_range must lie within \+-1000 px per view step"):
        get_method(name, disparity_range=(-1e300, 1e300))
    get_method(name, disparity_range=(-12.0, 12.0))  # a wide but real range still builds
