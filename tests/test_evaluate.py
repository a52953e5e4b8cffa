"""Evaluation: scoring rows, report files, scenes without GT, and the `iimdepth evaluate` command."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

from iimdepth.errors import InputError
from iimdepth.evaluate import GT_ROW, csv_text, evaluate, markdown_table, score, write_results
from iimdepth.lightfield import LightField


class Offset:
    """A fake method: the GT plus a constant (tests the harness, not an estimator)."""

    def __init__(self, name: str, offset: float):
        self.name = name
        self.offset = offset

    def estimate(self, lf, *, interval=None):
        base = lf.disparity if lf.disparity is not None else np.zeros(lf.size, np.float32)
        return (base + self.offset).astype(np.float32)


class Constant:
    name = "constant"

    def estimate(self, lf, *, interval=None):
        h, w = lf.size
        return np.tile(np.linspace(0, 1, w, dtype=np.float32), (h, 1))


def _lf(rng, gt=True, size=40):
    views = rng.random((9, 9, size, size, 3)).astype(np.float32)
    d = np.tile(np.linspace(-1, 1, size, dtype=np.float32), (size, 1)) if gt else None
    return LightField(views, disparity=d, meta={"source": "test"})


def test_rows_and_metrics(rng):
    lf = _lf(rng)
    ev = evaluate([("plane", lf)], [Offset("exact", 0.0), Offset("off", 0.05)], wmf=False, progress=False)
    by = {r.method: r for r in ev.rows}
    assert set(by) == {GT_ROW, "exact", "off"}
    assert by["exact"].metrics["mse_x100"] == pytest.approx(0.0, abs=1e-9)
    assert by["off"].metrics["mse_x100"] == pytest.approx(100 * 0.05**2, rel=1e-4)
    assert by["off"].metrics["rmse"] == pytest.approx(0.05, rel=1e-4)
    assert by["off"].metrics["badpix_0.07"] == 0.0
    assert by["off"].metrics["badpix_0.03"] == 100.0
    assert by["off"].runtime_s >= 0 and by["off"].cpu_s >= 0
    # DE/PSD of the GT row equal those of an exact estimate
    assert by[GT_ROW].metrics["de"] == pytest.approx(by["exact"].metrics["de"])
    assert "mse_x100" not in by[GT_ROW].metrics


def test_wmf_rows(rng):
    lf = _lf(rng)
    ev = evaluate([("plane", lf)], [Offset("off", 0.05)], wmf=True, wmf_options={"radius": 2}, progress=False)
    labels = [r.label for r in ev.rows]
    assert labels == [GT_ROW, "off", "off+wmf"]
    raw, filt = ev.rows[1], ev.rows[2]
    assert filt.runtime_s >= raw.runtime_s
    # a ramp is nearly unchanged by a weighted median (the filter keeps monotone structure)
    assert filt.metrics["rmse"] == pytest.approx(raw.metrics["rmse"], abs=0.01)


def test_scene_without_gt_gets_de_and_psd_only(rng, tmp_path):
    lf = _lf(rng, gt=False)
    ev = evaluate([("nogt", lf)], [Constant()], wmf=False, progress=False)
    assert [r.method for r in ev.rows] == ["constant"]
    assert set(ev.rows[0].metrics) == {"de", "psd", "heldout_mae"}  # the no-GT score needs no GT
    md = markdown_table(ev.rows)
    assert "| nogt | constant | no | – | – |" in md
    written = write_results(ev, tmp_path / "out")
    assert (tmp_path / "out" / "figure_nogt.png").stat().st_size > 1000
    data = json.loads(written["json"].read_text())
    assert data["rows"][0]["mse_x100"] is None and data["rows"][0]["de"] > 0


def test_report_files(rng, tmp_path):
    ev = evaluate([("a", _lf(rng)), ("b", _lf(rng, gt=False))], [Offset("off", 0.1)], wmf=False, progress=False)
    written = write_results(ev, tmp_path)
    for name in ("results.md", "results.csv", "results.json", "figure_a.png", "figure_b.png"):
        assert (tmp_path / name).is_file()
    rows = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert len(rows) == len(ev.rows) == 3
    assert float(rows[1]["mse_x100"]) == pytest.approx(1.0, rel=1e-4)
    assert rows[2]["mse_x100"] == ""
    assert not list(tmp_path.glob(".*part*"))  # atomic writes leave no temporaries
    assert csv_text(ev.rows).splitlines()[0].startswith("scene,method,wmf,runtime_s,cpu_s,mse_x100")
    assert written["markdown"].read_text().count("\n| ") == 4  # header + 3 rows


def test_score_border_and_errors(rng):
    d = rng.random((40, 40)).astype(np.float32)
    s = score(d, d)
    assert s["mse_x100"] == 0.0 and 0 < s["de"] <= 8
    with pytest.raises(InputError):
        evaluate([], [Constant()], progress=False)
    with pytest.raises(InputError, match="unknown method"):
        evaluate([("x", _lf(rng))], ["no-such-method"], progress=False)
    with pytest.raises(InputError, match="twice"):
        evaluate([("x", _lf(rng))], [Offset("o", 0), Offset("o", 1)], progress=False)


def test_cli_on_hci_folder(rng, tmp_path):
    from iimdepth.cli import cli
    from iimdepth.io.hci import write_hci

    params = {
        "intrinsics": {"focal_length_mm": 100.0, "image_resolution_x_px": 40, "image_resolution_y_px": 40,
                       "sensor_size_mm": 35.0},
        "extrinsics": {"num_cams_x": 9, "num_cams_y": 9, "baseline_mm": 10.0, "focus_distance_m": 1.0},
    }
    scene = write_hci(_lf(rng), tmp_path / "scene1", params=params)
    out = tmp_path / "ev"
    runner = CliRunner()
    res = runner.invoke(cli, ["evaluate", str(scene), "--methods", "cost-volume", "--option",
                              "cost-volume.n_labels=9", "--option", "cost-volume.disparity_range=[-1.5,1.5]",
                              "--wmf-radius", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "| scene1 | cost-volume | yes |" in res.output
    data = json.loads((out / "results.json").read_text())
    assert data["settings"]["method_options"] == {"cost-volume": {"n_labels": 9, "disparity_range": [-1.5, 1.5]}}
    assert (out / "figure_scene1.png").is_file()
    bad = runner.invoke(cli, ["evaluate", str(scene), "--methods", "nope", "--out", str(out)])
    assert bad.exit_code == 2 and "unknown" in bad.output
    bad = runner.invoke(cli, ["evaluate", str(tmp_path / "missing"), "--out", str(out)])
    assert bad.exit_code == 2 and "no such" in bad.output
    bad = runner.invoke(cli, ["evaluate", str(scene), "--option", "x=1", "--out", str(out)])
    assert bad.exit_code == 2 and "METHOD.KEY=VALUE" in bad.output


def test_folders_of_the_same_name_get_their_parents_names(rng, tmp_path):
    """`iimdepth decode` writes every capture's views to ``<out>/views``: several of them in one
    evaluation are named by their parents; the same folder twice is still refused."""
    from iimdepth.evaluate import scene_names
    from iimdepth.io.hci import write_hci

    params = {
        "intrinsics": {"focal_length_mm": 100.0, "image_resolution_x_px": 40, "image_resolution_y_px": 40,
                       "sensor_size_mm": 35.0},
        "extrinsics": {"num_cams_x": 9, "num_cams_y": 9, "baseline_mm": 10.0, "focus_distance_m": 1.0},
    }
    a = write_hci(_lf(rng, size=40), tmp_path / "antleg" / "views", params=params)
    b = write_hci(_lf(rng, size=40), tmp_path / "sim" / "views", params=params)
    c = write_hci(_lf(rng, size=40), tmp_path / "other", params=params)
    assert scene_names([a, b, c]) == ["antleg-views", "sim-views", "other"]
    ev = evaluate([a, b], [Offset("exact", 0.0)], wmf=False, progress=False)
    assert sorted({r.scene for r in ev.rows}) == ["antleg-views", "sim-views"]
    with pytest.raises(InputError, match="share a name"):
        evaluate([a, a], [Offset("exact", 0.0)], wmf=False, progress=False)


@pytest.mark.shared
@pytest.mark.slow
def test_antinous_crop_accuracy(antinous):
    """Regression guard on real data (a 192x192 crop, so it stays fast): loose bounds, measured values
    at the time of writing are in docs/evaluation.md."""
    sl = (slice(None), slice(None), slice(160, 352), slice(160, 352))
    lf = LightField(np.ascontiguousarray(antinous.views[sl]), disparity=antinous.disparity[160:352, 160:352])
    ev = evaluate([("crop", lf)], ["cost-volume"], wmf=True, progress=False)
    raw, filt = ev.rows[1], ev.rows[2]
    assert raw.metrics["badpix_0.07"] < 40 and raw.metrics["mse_x100"] < 40
    assert filt.metrics["mse_x100"] <= raw.metrics["mse_x100"] * 1.05


@pytest.mark.slow
def test_heldout_score_ranks_disturbed_maps_and_sparsification_is_drawn(tmp_path):
    """The no-GT column orders maps as their GT errors do (Spearman 1 here), and a method with a
    confidence gets its sparsification curve, the 80 % column and a figure."""
    from iimdepth.evaluate import rank_correlations
    from iimdepth.synth import generate

    lf = generate(4, size=48, views=9, noise_sigma=0.0)

    class Noisy(Offset):
        def estimate(self, lf, *, interval=None):
            rng = np.random.default_rng(0)
            return (lf.disparity + self.offset * rng.standard_normal(lf.size)).astype(np.float32)

    class Confident(Noisy):
        def estimate_with_confidence(self, lf, *, interval=None):
            d = self.estimate(lf)
            return d, np.exp(-np.abs(d - lf.disparity) / 0.1)  # an oracle confidence

    methods = [Noisy("n1", 0.05), Noisy("n2", 0.2), Noisy("n3", 0.5), Confident("c", 0.1)]
    ev = evaluate([("s", lf)], methods, wmf=False, progress=False)
    by = {r.method: r for r in ev.rows}
    h = [by[m].metrics["heldout_mae"] for m in ("n1", "n2", "n3")]
    assert h[0] < h[1] < h[2]
    assert by[GT_ROW].metrics["heldout_mae"] < h[0]
    rc = rank_correlations(ev.rows)["s"]
    assert rc["badpix_0.07"] == pytest.approx(1.0) and rc["mse_x100"] == pytest.approx(1.0)
    assert by["c"].sparsification["badpix"][-1] < by["c"].sparsification["badpix"][0]
    assert by["c"].metrics["badpix_0.07_kept80"] < by["c"].metrics["badpix_0.07"]
    assert "badpix_0.07_kept80" not in by["n1"].metrics and by["n1"].sparsification is None
    written = write_results(ev, tmp_path / "out")
    assert written["sparsification:s"].stat().st_size > 1000
    md = written["markdown"].read_text()
    assert "Held-out-view score against the truth" in md and "| s | 4 | 1.000 | 1.000 |" in md
    data = json.loads(written["json"].read_text())
    assert [r for r in data["rows"] if r["method"] == "c"][0]["sparsification"]["ause_badpix"] >= 0


def test_scene_names_that_sanitise_alike_get_their_own_figures_and_a_bar_is_escaped(rng, tmp_path):
    # "a b" and "a_b" both became figure_a_b.png: the second figure replaced the first
    ev = evaluate([("a b", _lf(rng, size=32)), ("a_b", _lf(rng, size=32)), ("c|d", _lf(rng, size=32))],
                  [Offset("exact", 0.0)], wmf=False, progress=False)
    written = write_results(ev, tmp_path / "out")
    figures = sorted(p.name for p in (tmp_path / "out").glob("figure_*.png"))
    assert figures == ["figure_a_b-2.png", "figure_a_b.png", "figure_c_d.png"] and len(written) >= 6
    assert "| c\\|d | exact |" in markdown_table(ev.rows)


def test_cli_reads_views_by_pattern_and_refuses_a_second_writer(rng, tmp_path):
    import subprocess
    import sys

    from iimdepth.cli import cli
    from iimdepth.io.images import write_image

    lf = _lf(rng, size=32)
    folder = tmp_path / "gen"
    folder.mkdir()
    for v in range(9):
        for u in range(9):
            write_image(folder / f"img-{v}-{u}.png", lf.views[v, u])
    runner = CliRunner()
    r = runner.invoke(cli, ["evaluate", str(folder), "--pattern", "img-{v}-{u}.png", "--methods", "cost-volume",
                            "--option", "cost-volume.n_labels=9", "--no-wmf", "--no-figures", "--out", str(tmp_path / "e")])
    assert r.exit_code == 0, r.output
    assert "| gen | cost-volume | no |" in r.output
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / f".busy.{other.pid}-abcdefgh.part").mkdir()
        for args in (["evaluate", str(folder), "--pattern", "img-{v}-{u}.png"], ["predict", str(folder), "--pattern",
                                                                                 "img-{v}-{u}.png"]):
            r = runner.invoke(cli, [*args, "--out", str(tmp_path / "busy")])
            assert r.exit_code == 2 and f"another process (PID {other.pid})" in r.output, r.output
    finally:
        other.kill()
        other.wait()


def test_a_bad_method_option_names_the_option(rng):
    with pytest.raises(InputError, match=r"--option cost-volume\.n_labels: n_labels must be an integer"):
        evaluate([("s", _lf(rng, size=32))], ["cost-volume"], method_options={"cost-volume": {"n_labels": "abc"}},
                 wmf=False, progress=False)


class WithHole:
    """A fake method whose estimate has a NaN hole (a plug-in that returns no value somewhere)."""

    name = "with-hole"

    def estimate(self, lf, *, interval=None):
        d = (lf.disparity if lf.disparity is not None else np.zeros(lf.size, np.float32)).copy()
        d[18:22, 18:22] = np.nan
        return d


def test_a_failing_scene_or_method_keeps_the_other_rows(rng, tmp_path):
    """Audit 2026-12-23: a 5x5 scene among 9x9 ones (or NaN in one method's map) stopped the evaluation
    with exit 2 and nothing written, after the work on the others. Now the rest is scored and written, the
    failures are named (scene and method) in results.md/json and on stderr, and the exit code is 1."""
    from iimdepth.cli import cli
    from iimdepth.io.hci import write_hci

    good = write_hci(_lf(rng), tmp_path / "good")
    small = write_hci(LightField(rng.random((5, 5, 40, 40, 3)).astype(np.float32),
                                 disparity=np.zeros((40, 40), np.float32)), tmp_path / "small")
    out = tmp_path / "ev"
    res = CliRunner().invoke(cli, ["evaluate", str(good), str(small), "--methods", "cost-volume", "--option",
                                   "cost-volume.n_labels=9", "--no-figures", "--out", str(out)])
    assert res.exit_code == 1, res.output
    assert "| good | cost-volume | yes |" in res.output
    assert f"FAILED cost-volume on {small}: a star of 9 views per direction" in res.stderr
    md = (out / "results.md").read_text()
    assert "## Failed" in md and "small / cost-volume" in md and "WMF radius" in md
    data = json.loads((out / "results.json").read_text())
    assert [(f["scene"], f["method"]) for f in data["settings"]["failures"]] == [("small", "cost-volume")]
    assert data["settings"]["scene_settings"]["good"] == {"wmf_radius": 2, "intervals": {"cost-volume": 1}}  # 40 px views
    # nothing scored at all: a user error, exit 2, nothing written
    res = CliRunner().invoke(cli, ["evaluate", str(small), "--methods", "cost-volume", "--out", str(tmp_path / "e2")])
    assert res.exit_code == 2 and "a star of 9 views" in res.output and not (tmp_path / "e2").exists()
    # the API raises by default, naming the scene and the method; keep_going records it instead
    lf = _lf(rng)
    with pytest.raises(InputError, match="with-hole on scene-a: estimate has 16 non-finite"):
        evaluate([("scene-a", lf)], [WithHole()], wmf=False)
    ev = evaluate([("scene-a", lf), ("scene-b", _lf(rng))], [WithHole(), Offset("off", 0.1)], wmf=False,
                  keep_going=True)
    assert [f["method"] for f in ev.settings["failures"]] == ["with-hole", "with-hole"]
    assert [r.method for r in ev.rows if r.method != GT_ROW] == ["off", "off"]


def test_no_reference_scores_leave_nan_out(rng):
    """DE of a map with a hole, on a scene without GT: the hole is no grey level (it counted as level 0)."""
    from iimdepth import metrics as M

    d = np.tile(np.linspace(0, 1, 40, dtype=np.float32), (40, 1))
    d[10:20, 10:20] = np.nan
    assert score(d, None, border=0)["de"] == pytest.approx(M.discrete_entropy(d))
    assert score(d, None, border=0)["de"] != pytest.approx(M.discrete_entropy(M.to_8bit(d)))


def test_rank_correlation_of_maps_all_equally_wrong_is_undefined_without_a_warning(recwarn):
    """Every map 100 % bad (a capture whose GT lies outside the searched range): no order to compare, so
    None, not scipy's ConstantInputWarning on the console."""
    from iimdepth.evaluate import Row, rank_correlations

    rows = [Row("s", m, False, 1.0, {"heldout_mae": h, "badpix_0.07": 100.0, "mse_x100": e})
            for m, h, e in (("a", 0.01, 5.0), ("b", 0.02, 7.0), ("c", 0.03, 9.0))]
    rc = rank_correlations(rows)["s"]
    assert rc["badpix_0.07"] is None and rc["mse_x100"] == pytest.approx(1.0)
    assert not [w for w in recwarn if "constant" in str(w.message).lower()]
