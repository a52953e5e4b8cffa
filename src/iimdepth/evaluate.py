"""Evaluation of depth methods on light-field scenes: metrics, tables (Markdown, CSV, JSON), figures.

The building blocks are plain functions so that the comparison networks and the benchmarks reuse them;
this module sits above `iimdepth.pipeline` (it runs captures through the pipeline's stages, the
pipeline imports nothing from here):

* `load_scene` reads a scene folder (HCI benchmark format or a generic view folder) into a `LightField`;
  a raw integral-imaging capture is decoded by the pipeline's own load stage (`iimdepth.pipeline.load_input`)
  and then runs through the pipeline's method choice, estimate and filter stages, as ``iimdepth run``
  runs it (its ground truth, where it has one, is the decoded centre view's: simulated captures);
* `run_method` times one method (any `iimdepth.methods.DepthMethod`) on one light field;
* `refine_wmf` applies the paper's weighted median filter guided by the centre view;
* `score` computes every metric of `iimdepth.metrics` for one map (GT metrics only where GT exists);
* `heldout_score` is the no-ground-truth score of `iimdepth.consistency` on the views a method did not
  read; `evaluate` adds it to every row, and `rank_correlations` measures how well it ranks the methods
  of a scene as the ground truth does (Spearman's rho against BadPix(0.07) and MSE x100);
* methods that give a confidence (`iimdepth.methods.estimate`) get its sparsification curve
  (`iimdepth.metrics.sparsification`), drawn per scene by `sparsification_figure`;
* `evaluate` runs methods x scenes (raw and, with ``wmf=True``, WMF-filtered) and returns `Evaluation`;
* `write_results` writes ``results.md``, ``results.csv``, ``results.json`` and one figure per scene.

Rows of an evaluation are `Row` objects; their ``metrics`` dict uses the keys of `METRIC_COLUMNS`.
Discrete entropy (DE) and PSD are computed on the 8-bit version of each map (`metrics.to_8bit`), as the
paper does for its depth images; scenes without ground truth get DE and PSD only.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from iimdepth import metrics as M
from iimdepth.errors import InputError, naming
from iimdepth.refine import default_radius
from iimdepth.lightfield import LightField

#: (key in Row.metrics, Markdown header, format)
METRIC_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("mse_x100", "MSE x100", "{:.3f}"),
    ("rmse", "RMSE", "{:.4f}"),
    ("badpix_0.07", "BadPix 0.07 (%)", "{:.2f}"),
    ("badpix_0.03", "BadPix 0.03 (%)", "{:.2f}"),
    ("badpix_0.01", "BadPix 0.01 (%)", "{:.2f}"),
    ("de", "DE (bits)", "{:.3f}"),
    ("psd", "PSD", "{:.3f}"),
    ("heldout_mae", "held-out MAE", "{:.5f}"),
    ("badpix_0.07_kept80", "BadPix 0.07, 80 % most confident (%)", "{:.2f}"),
)

GT_ROW = "ground truth"


@dataclass
class Row:
    """One (scene, method, filter) result. ``disparity`` is kept for figures, not serialised."""

    scene: str
    method: str
    wmf: bool
    runtime_s: float | None
    metrics: dict[str, float]
    disparity: np.ndarray | None = field(default=None, repr=False)
    cpu_s: float | None = None
    sparsification: dict | None = field(default=None, repr=False)

    @property
    def label(self) -> str:
        return f"{self.method}+wmf" if self.wmf else self.method

    def as_dict(self) -> dict[str, Any]:
        d = {"scene": self.scene, "method": self.method, "wmf": self.wmf, "runtime_s": self.runtime_s,
             "cpu_s": self.cpu_s}
        d.update({k: self.metrics.get(k) for k, _, _ in METRIC_COLUMNS})
        if self.sparsification is not None:
            d["sparsification"] = self.sparsification
        return d


@dataclass
class Evaluation:
    """All rows of an evaluation, the scenes (centre view and GT only, as 1x1-view light fields) and the
    settings used."""

    rows: list[Row]
    scenes: dict[str, LightField]
    settings: dict[str, Any]

    def table(self) -> list[dict[str, Any]]:
        return [r.as_dict() for r in self.rows]


# -- scenes --------------------------------------------------------------------------------------------
def scene_names(paths) -> list[str]:
    """A name per scene folder: the folder's name, with parent folders joined by ``-`` where two folders
    share it (``antleg_decoded/views`` and ``sim/views`` -> ``antleg_decoded-views``, ``sim-views``:
    the decode command writes every capture's views to a folder called ``views``)."""
    parts = [Path(os.path.abspath(p)).parts for p in paths]  # '..' folded, symlinks kept
    depth = [1] * len(parts)
    while True:
        names = ["-".join(pt[-d:]) for pt, d in zip(parts, depth)]
        dup = {n for n in names if names.count(n) > 1}
        grow = [i for i, n in enumerate(names) if n in dup and depth[i] < len(parts[i]) - 1]
        if not grow:
            return names
        for i in grow:
            depth[i] += 1


def load_scene(path: str | os.PathLike, pattern: str | None = None) -> LightField:
    """Read a scene folder: HCI format (`iimdepth.io.hci.read_hci`) or a generic view folder (named by
    `pattern`, where given)."""
    from iimdepth.io.views import read_lightfield

    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such scene folder")
    return read_lightfield(p, pattern=pattern)


def is_capture(path: str | os.PathLike) -> bool:
    """True when `path` is a raw integral-imaging capture (an EIA image or capture folder), which
    `evaluate` decodes and runs as ``iimdepth run`` does."""
    from iimdepth.io.inputs import detect_input

    return Path(path).exists() and detect_input(path) == "capture"


def runs_as_capture(path: str | os.PathLike) -> bool:
    """A raw capture (`is_capture`), or the views `iimdepth decode` wrote from one: both run through
    ``iimdepth run``'s stages with its capture defaults (method options, +-1 px search, WMF radius,
    signal mask), so `evaluate` and `run` agree on them."""
    from iimdepth.pipeline import is_decoded_capture

    return is_capture(path) or (Path(path).is_dir() and is_decoded_capture(Path(path)))


class _CapturePath:
    """How `evaluate` runs a raw capture: the pipeline's stages with the settings of ``iimdepth run``
    (decode, ROI and balance; each method built as `run` builds it for captures, e.g. the IIM disparity
    range; the star interval `run` picks; the WMF at `run`'s radius unless one is given), and the
    held-out-view score on the pixels that carry signal (`run`'s dark-field rule) inside the border."""

    def __init__(self, methods, options: dict | None, interval: int | None, wmf_options: dict) -> None:
        from iimdepth.pipeline import RunSettings

        self.names = methods
        self.options = options or {}
        self.settings = RunSettings(interval=interval, wmf_radius=wmf_options.get("radius"),
                                    wmf_sigma=wmf_options.get("sigma", 25.5), progress=False)
        self._objs: list | None = None

    def load(self, path) -> LightField:
        from iimdepth.pipeline import load_input

        return load_input(path, self.settings).lightfield

    def methods(self, given: list) -> list:
        """The method objects for captures: names built by `iimdepth.pipeline.choose_method` for a
        capture, objects as given."""
        from iimdepth.pipeline import choose_method

        if self._objs is None:
            self._objs = [choose_method(m, self.options.get(m, {}), kind="capture")[0] if isinstance(m, str) else o
                          for m, o in zip(self.names, given)]
        return self._objs

    def estimate(self, method, lf: LightField, source: str):
        """(disparity, seconds, confidence, interval) through `iimdepth.pipeline.estimate`."""
        import warnings

        from iimdepth.errors import InputWarning
        from iimdepth.pipeline import estimate, ground_truth_beyond_range

        name = getattr(method, "name", type(method).__name__)
        note = ground_truth_beyond_range(lf, method, option=f"--option {name}.disparity_range")  # as run warns
        if note:
            warnings.warn(f"{source} ({name}): {note}", InputWarning, stacklevel=2)
        t0 = time.perf_counter()
        d, interval, conf = estimate(method, lf, self.settings, source=source)
        return d, time.perf_counter() - t0, conf, interval

    def refine(self, d: np.ndarray, lf: LightField) -> tuple[np.ndarray, float]:
        from iimdepth.pipeline import refine

        t0 = time.perf_counter()
        out, _ = refine(d, lf, self.settings)
        return out, time.perf_counter() - t0

    @staticmethod
    def signal(lf: LightField) -> np.ndarray | None:
        from iimdepth.pipeline import signal_mask

        return signal_mask(lf.centre_view.mean(axis=2), None)[0]


# -- stages --------------------------------------------------------------------------------------------
def _interval_used(method, lf: LightField, used: int | None) -> int | None:
    """The star interval `method` ran at on `lf`: `used` where known, else the one it picks itself."""
    from iimdepth.methods import method_interval

    if used is not None:
        return int(used)
    try:
        return int(method_interval(method, lf, None))
    except InputError:  # a method that reads no star at an interval
        return None


def run_method(method, lf: LightField, *, interval: int | None = None
               ) -> tuple[np.ndarray, float, np.ndarray | None]:
    """Run `method` (a `DepthMethod`) on `lf`; return (disparity float32 (H, W), wall-clock seconds,
    confidence (H, W) or None where the method gives none: `iimdepth.methods.estimate`)."""
    from iimdepth.methods import estimate

    t0 = time.perf_counter()
    d, conf = estimate(method, lf, interval=interval)
    return d, time.perf_counter() - t0, conf


def heldout_score(lf: LightField, disparity: np.ndarray, method, *, interval: int | None = None,
                  border: int = M.HCI_BORDER, signal: np.ndarray | None = None) -> float | None:
    """`iimdepth.consistency` ``heldout_views_mae`` of `disparity` on the views `method` did not read
    (inside the metrics' border and, where given, on the `signal` pixels; None where no view is held out)."""
    from iimdepth.consistency import heldout_consistency
    from iimdepth.methods import views_read

    h, w = disparity.shape
    mask = M.evaluation_mask((h, w), border=border)  # `evaluate` has checked that the border leaves pixels
    if signal is not None:
        mask = mask & signal
    try:
        read = views_read(method, lf, interval=interval)
    except InputError:  # the method's star does not fit: the method itself says so, naming the scene
        return None
    return heldout_consistency(lf, disparity, read, mask=mask, keep_map=False).heldout_views_mae


def refine_wmf(disparity: np.ndarray, lf: LightField, **options: Any) -> tuple[np.ndarray, float]:
    """The paper's weighted median filter guided by the centre view; (filtered, seconds)."""
    from iimdepth.refine import weighted_median

    t0 = time.perf_counter()
    out = weighted_median(disparity, lf.centre_view, **options)
    return out, time.perf_counter() - t0


def score(
    disparity: np.ndarray, gt: np.ndarray | None = None, *, border: int = M.HCI_BORDER,
    mask: np.ndarray | None = None,
) -> dict[str, float]:
    """Every metric for one map: GT metrics (if `gt` is given) plus DE and PSD of its 8-bit image.

    DE and PSD are computed inside the same border as the GT metrics, so maps are compared on the
    same pixels (a border of 0 keeps the whole map).
    """
    out: dict[str, float] = {}
    if gt is not None:
        out.update(M.error_metrics(disparity, gt, border=border, mask=mask))
    h, w = disparity.shape
    inner = disparity[border : h - border, border : w - border]
    img8 = M.to_8bit(inner)
    out["de"] = M.discrete_entropy(inner)  # NaN (no depth) left out, as the metric's doc says; equal elsewhere
    out["psd"] = M.power_spectrum_density(img8)
    return out


def _method_objects(methods: Sequence[Any], options: dict[str, dict] | None):
    from iimdepth.methods import get_method

    objs = []
    for m in methods:
        if not isinstance(m, str):
            objs.append(m)
            continue
        given = (options or {}).get(m, {})
        try:
            objs.append(get_method(m, **given))
        except InputError as exc:  # name the options it came from (a bare "n_labels must be ..." did not)
            if not given:
                raise
            raise InputError(f"--option {m}.{'/'.join(sorted(given))}: {exc}") from None
    return _unique(objs)


def _unique(objs: list) -> list:
    """`objs`, or an `InputError` when two methods share a name."""
    names = [getattr(m, "name", type(m).__name__) for m in objs]
    if len(set(names)) != len(names):
        raise InputError(f"methods listed twice: {', '.join(names)}")
    return objs


def evaluate(
    scenes: Iterable[str | os.PathLike | tuple[str, LightField]],
    methods: Sequence[Any],
    *,
    wmf: bool = True,
    wmf_options: dict[str, Any] | None = None,
    method_options: dict[str, dict] | None = None,
    interval: int | None = None,
    border: int = M.HCI_BORDER,
    keep_maps: bool = True,
    progress: bool = True,
    pattern: str | None = None,
    keep_going: bool = False,
) -> Evaluation:
    """Run every method on every scene and score the results.

    Parameters
    ----------
    scenes : iterable of paths, or of (name, LightField) pairs
        Scene folders (HCI or views), or raw integral-imaging captures (`is_capture`), which run through
        the pipeline's stages as ``iimdepth run`` runs them (`_CapturePath`).
    methods : sequence of registry names (`iimdepth.methods.available`) or `DepthMethod` objects
    wmf : bool
        Also score each method's map after the weighted median filter (rows with ``wmf=True``; their
        runtime includes the method's).
    wmf_options : dict, optional
        Keyword options of `iimdepth.refine.weighted_median` (radius, sigma, weight); without a radius,
        `run`'s (`iimdepth.refine.default_radius`: 7 for views of 112 px and more, less on smaller ones).
    method_options : dict, optional
        ``{method name: {option: value}}`` passed to the registry factories.
    interval : int, optional
        Star interval for every method (default: each method's choice).
    border : int
        Pixels ignored on each side by every metric (HCI: 15).
    keep_maps : bool
        Keep the disparity maps in the rows (for figures).
    keep_going : bool
        A scene or method that fails with an `InputError` (a grid too small for a network, a GT the
        border leaves nothing of, NaN in an estimate) is recorded in ``settings["failures"]`` and the rest
        goes on (the CLI: exit 1), instead of raising and losing the finished rows.

    Returns
    -------
    Evaluation
    """
    from tqdm import tqdm

    for name, what, value in (("scenes", "paths", scenes), ("methods", "names", methods)):
        if isinstance(value, (str, bytes, os.PathLike)):  # one name was read letter by letter
            raise InputError(f"{name} must be a list of {what}, got the single {value!r}; pass [{value!r}]")
    for name, value in (("wmf_options", wmf_options), ("method_options", method_options)):
        if value is not None and not isinstance(value, dict):
            raise InputError(f"{name} must be a dict, got {type(value).__name__}")
    bad = [k for k, v in (method_options or {}).items() if not isinstance(v, dict)]
    if bad:
        raise InputError(f"method_options[{bad[0]!r}] must be a dict of options, got "
                         f"{type(method_options[bad[0]]).__name__}")
    scenes = list(scenes)  # read twice below: a generator was used up by the first reading ("no scene given")
    if not methods:
        raise InputError("no method given")
    for m in methods:
        if not isinstance(m, str) and not hasattr(m, "estimate"):
            raise InputError(f"methods must be registry names or DepthMethod objects, got {m!r}")
    wopts = dict(wmf_options or {})
    items: list[tuple[str, LightField | str]] = []
    folders = [s for s in scenes if not isinstance(s, tuple)]
    auto = iter(scene_names(folders))
    for s in scenes:
        if isinstance(s, tuple):
            items.append((str(s[0]), s[1]))
        else:
            items.append((next(auto), s))
    if not items:
        raise InputError("no scene given")
    if isinstance(border, bool) or not isinstance(border, (int, np.integer)) or border < 0:
        raise InputError(f"--border must be a whole number of pixels >= 0, got {border!r}")
    for n, src in items:  # fail before any work on a missing scene
        if not isinstance(src, LightField) and not Path(src).is_dir():
            if not Path(src).exists():
                raise InputError(f"{src}: no such scene folder or capture")
            if not is_capture(src):
                raise InputError(f"{src}: neither a scene folder nor a raw capture image")
    names = [n for n, _ in items]
    if len(set(names)) != len(names):
        raise InputError(f"two scenes share a name: {', '.join(names)}")

    from iimdepth.methods import star_views

    rows: list[Row] = []
    loaded: dict[str, LightField] = {}
    kinds: dict[str, str] = {}
    captures = _CapturePath(list(methods), method_options, interval, wopts)
    # built before any work (a bad option fails now); only captures: only as run builds them for captures
    # (the view-folder objects would load every network a second time)
    is_cap = {name: not isinstance(src, LightField) and runs_as_capture(src) for name, src in items}
    if all(is_cap.values()):
        objs = _unique(captures.methods(list(methods)))
    else:
        objs = _method_objects(methods, method_options)
    bar = tqdm(total=len(items) * len(objs), desc="evaluate", unit="run", disable=not progress)
    failures: list[dict[str, Any]] = []
    scene_settings: dict[str, dict[str, Any]] = {}

    def failed(name: str, label: Any, method: str | None, exc: InputError) -> None:
        """With `keep_going`, note what failed and go on; else raise it naming the scene (and method)."""
        err = naming(label, exc)
        if method is not None:  # which method failed, not only where
            err = InputError(f"{method} on {err}")
        if not keep_going:
            raise err from None
        failures.append({"scene": name, "method": method, "error": str(err)})

    try:
        for name, src in items:
            label = src if not isinstance(src, LightField) else name
            capture = is_cap[name]
            kinds[name] = "capture" if capture else "views"
            try:
                if capture:
                    lf = captures.load(src)
                else:
                    lf = src if isinstance(src, LightField) else load_scene(src, pattern)
                if lf.disparity is not None:  # before this scene's work: a GT that scores nothing is refused
                    M.check_ground_truth(lf.disparity, border=border, source=str(label))
                elif 2 * border >= min(lf.size):  # the no-reference scores keep the same border: refused alike
                    raise InputError(f"{label}: --border {border} leaves no pixel of its {lf.size[1]}x{lf.size[0]} "
                                     f"views to score; give a smaller --border")
                scene_objs = captures.methods(objs) if capture else objs
                if interval is not None and not capture:  # --interval checked as run checks it, before any work
                    for m in scene_objs:
                        if star_views(m):
                            lf.star_interval(star_views(m), interval)
            except InputError as exc:
                failed(name, label, None, exc)
                bar.update(len(objs))
                continue
            vc, uc = lf.centre_index  # keep only what figures need: the centre view and the GT
            loaded[name] = LightField(lf.views[vc : vc + 1, uc : uc + 1].copy(), disparity=lf.disparity,
                                      meta=lf.meta)
            gt = lf.disparity
            signal = captures.signal(lf) if capture else None
            radius = wopts.get("radius") or default_radius(lf.size)  # as both paths filter (`run`'s rule)
            scene_settings[name] = {"wmf_radius": int(radius) if wmf else None, "intervals": {}}

            def scored(d, m, conf, truth=gt, used=interval):
                out = score(d, truth, border=border)
                out["heldout_mae"] = heldout_score(lf, d, m, interval=used, border=border, signal=signal)
                curve = None
                if conf is not None and gt is not None:
                    curve = M.sparsification(d, gt, conf, border=border)
                    out["badpix_0.07_kept80"] = curve["badpix_kept_80"]
                return out, curve

            if gt is not None:  # the GT's own held-out score: the floor set by noise and occlusions
                rows.append(Row(name, GT_ROW, False, None, scored(gt, scene_objs[0], None, None)[0],
                                gt if keep_maps else None))
            for m in scene_objs:
                mname = getattr(m, "name", type(m).__name__)
                bar.set_postfix_str(f"{name}: {mname}")
                c0 = time.process_time()
                used = interval
                try:
                    if capture:
                        d, dt, conf, used = captures.estimate(m, lf, str(src))
                    else:
                        d, dt, conf = run_method(m, lf, interval=interval)
                    c1 = time.process_time()
                    metrics, curve = scored(d, m, conf, used=used)
                    done = [Row(name, mname, False, dt, metrics, d if keep_maps else None, cpu_s=c1 - c0,
                                sparsification=curve)]
                    if wmf:
                        c2 = time.process_time()
                        f, ft = (captures.refine(d, lf) if capture
                                 else refine_wmf(d, lf, **{"radius": default_radius(lf.size), **wopts}))
                        c3 = time.process_time()
                        metrics, curve = scored(f, m, conf, used=used)
                        done.append(Row(name, mname, True, dt + ft, metrics, f if keep_maps else None,
                                        cpu_s=(c1 - c0) + (c3 - c2), sparsification=curve))
                except InputError as exc:  # name the scene and method it failed on
                    failed(name, label, mname, exc)
                    bar.update(1)
                    continue
                rows.extend(done)
                scene_settings[name]["intervals"][mname] = _interval_used(m, lf, used)
                bar.update(1)
    finally:
        bar.close()
    settings = {
        "methods": [getattr(m, "name", type(m).__name__) for m in objs],
        "method_options": method_options or {},
        "wmf": wmf,
        "wmf_options": wopts,
        "interval": interval,
        "border": border,
        "scenes": {n: (str(s) if not isinstance(s, LightField) else s.meta.get("source", "in memory"))
                   for n, s in items},
        "scene_kinds": kinds,
        # what each scene ran with where it is the scene's own: the filter radius (from the view size unless
        # --wmf-radius), each method's star interval (its own choice unless --interval)
        "scene_settings": scene_settings,
        "failures": failures,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        # which network weights each method ran (the shipped default depends on the CPU: choose_weights)
        "networks": {getattr(m, "name", type(m).__name__): c["weights"] for m in objs
                     if isinstance(c := getattr(m, "compute", None), dict) and "weights" in c},
    }
    return Evaluation(rows=rows, scenes=loaded, settings=settings)


# -- tables ------------------------------------------------------------------------------------------
def _md_cell(text: Any) -> str:
    """`text` for a Markdown table cell or line: a ``|`` escaped (it would split the row), newlines joined."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def _fmt(v: Any, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return fmt.format(v)


def markdown_table(rows: Sequence[Row]) -> str:
    """A Markdown table: one line per row, '–' where a metric does not apply (no GT)."""
    head = ["Scene", "Method", "WMF"] + [h for _, h, _ in METRIC_COLUMNS] + ["Runtime (s)", "CPU (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 3 + ["---:"] * (len(head) - 3)) + "|"]
    for r in rows:
        cells = [_md_cell(r.scene), r.method, "yes" if r.wmf else "no"]
        cells += [_fmt(r.metrics.get(k), f) for k, _, f in METRIC_COLUMNS]
        cells.append(_fmt(r.runtime_s, "{:.2f}"))
        cells.append(_fmt(r.cpu_s, "{:.2f}"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def csv_text(rows: Sequence[Row]) -> str:
    cols = ["scene", "method", "wmf", "runtime_s", "cpu_s"] + [k for k, _, _ in METRIC_COLUMNS]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        d = r.as_dict()
        w.writerow({k: ("" if d[k] is None else d[k]) for k in cols})
    return buf.getvalue()


def json_text(ev: Evaluation) -> str:
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    data = {"settings": ev.settings, "rows": [{k: clean(v) for k, v in r.as_dict().items()} for r in ev.rows],
            "against_baseline": {"raw": against_baseline(ev.rows, wmf=False), "wmf": against_baseline(ev.rows, wmf=True)}}
    return json.dumps(data, indent=2, default=str) + "\n"


# -- methods against the first one ----------------------------------------------------------------------
def against_baseline(rows: Sequence[Row], *, wmf: bool = False) -> dict[str, dict[str, Any]]:
    """Each method against the first method of the rows (the baseline, e.g. today's default): the scenes
    with GT where it has both the lower MSE x100 and the lower BadPix(0.07), and the scenes without GT
    where it has the lower held-out MAE (`heldout_mae`), on the raw (``wmf=False``) or filtered maps.

    Issue 19's rule for a new default on captures reads off it: both lower on at least 5 of 6 simulated
    captures, and the lower held-out MAE on the real one."""
    sel = [r for r in rows if r.method != GT_ROW and r.wmf == wmf]
    methods = list(dict.fromkeys(r.method for r in sel))
    if len(methods) < 2:
        return {}
    base, by = methods[0], {(r.scene, r.method): r.metrics for r in sel}
    scenes = list(dict.fromkeys(r.scene for r in sel))
    out: dict[str, dict[str, Any]] = {}
    for m in methods[1:]:
        gt_scenes, both, no_gt, lower = [], [], [], []
        for sc in scenes:
            a, b = by.get((sc, m)), by.get((sc, base))
            if a is None or b is None:
                continue
            if a.get("mse_x100") is not None and b.get("mse_x100") is not None:
                gt_scenes.append(sc)
                if a["mse_x100"] < b["mse_x100"] and a["badpix_0.07"] < b["badpix_0.07"]:
                    both.append(sc)
            elif a.get("heldout_mae") is not None and b.get("heldout_mae") is not None:
                no_gt.append(sc)
                if a["heldout_mae"] < b["heldout_mae"]:
                    lower.append(sc)
        out[m] = {"baseline": base, "gt_scenes": len(gt_scenes), "lower_mse_and_badpix_0.07": both,
                  "scenes_without_gt": len(no_gt), "lower_heldout_mae": lower}
    return out


def _baseline_section(rows: Sequence[Row]) -> str:
    lines = []
    for wmf in (False, True):
        for m, e in against_baseline(rows, wmf=wmf).items():
            if not lines:
                lines = [f"\n## Against the first method ({e['baseline']})\n",
                         "Scenes with ground truth where a method has both the lower MSE x100 and the lower BadPix "
                         "0.07, and scenes without it where it has the lower held-out MAE.\n",
                         "| method | WMF | lower MSE x100 and BadPix 0.07 | lower held-out MAE (no GT) |",
                         "|---|---|---|---|"]
            both, low = e["lower_mse_and_badpix_0.07"], e["lower_heldout_mae"]
            lines.append(f"| {m} | {'yes' if wmf else 'no'} | {len(both)} of {e['gt_scenes']}"
                         f"{': ' + ', '.join(map(_md_cell, both)) if both else ''} | {len(low)} of "
                         f"{e['scenes_without_gt']}{': ' + ', '.join(map(_md_cell, low)) if low else ''} |")
    return "\n".join(lines) + "\n" if lines else ""


# -- the no-GT score against the truth ------------------------------------------------------------------
def rank_correlations(rows: Sequence[Row], *, wmf: bool | None = False) -> dict[str, dict[str, Any]]:
    """Per scene with GT, Spearman's rank correlation between ``heldout_mae`` and each of BadPix(0.07)
    and MSE x100 over the scene's method rows (GT row left out); ``wmf``: only raw rows (False), only
    filtered ones (True), or both (None). Scenes with fewer than 3 scored rows get no entry."""
    from scipy.stats import spearmanr

    out: dict[str, dict[str, Any]] = {}
    for scene in dict.fromkeys(r.scene for r in rows):
        sel = [r for r in rows if r.scene == scene and r.method != GT_ROW and (wmf is None or r.wmf == wmf)
               and r.metrics.get("heldout_mae") is not None and "badpix_0.07" in r.metrics]
        if len(sel) < 3:
            continue
        score_ = [r.metrics["heldout_mae"] for r in sel]
        entry: dict[str, Any] = {"rows": [r.label for r in sel]}
        for key in ("badpix_0.07", "mse_x100"):
            truth = [r.metrics[key] for r in sel]
            if len(set(score_)) < 2 or len(set(truth)) < 2:  # no order to compare (every map 100 % bad):
                entry[key] = None  # undefined, said as such rather than scipy's ConstantInputWarning
                continue
            rho = spearmanr(score_, truth).statistic
            entry[key] = None if not np.isfinite(rho) else float(rho)
        out[scene] = entry
    return out


def _rank_section(rows: Sequence[Row]) -> str:
    parts = []
    for wmf, what in ((False, "the methods' raw maps"), (None, "raw and WMF-filtered maps together")):
        rc = rank_correlations(rows, wmf=wmf)
        if not rc:
            continue
        lines = [f"\n## Held-out-view score against the truth ({what})\n",
                 "Spearman's rank correlation, per scene across its maps, between `heldout_mae` (no ground "
                 "truth: `iimdepth.consistency`) and the ground-truth errors (1: the same order).\n",
                 "| scene | maps | rho with BadPix 0.07 | rho with MSE x100 |", "|---|---:|---:|---:|"]
        for scene, e in rc.items():
            lines.append(f"| {_md_cell(scene)} | {len(e['rows'])} | {_fmt(e['badpix_0.07'], '{:.3f}')} | "
                         f"{_fmt(e['mse_x100'], '{:.3f}')} |")
        for key in ("badpix_0.07", "mse_x100"):
            vals = [e[key] for e in rc.values() if e[key] is not None]
            if vals:
                lines.append(f"\nMean over {len(vals)} scenes, rho with {key}: {np.mean(vals):.3f}")
        parts.append("\n".join(lines) + "\n")
    return "".join(parts)


# -- figures -----------------------------------------------------------------------------------------
def figure_grid(
    lf: LightField, maps: Sequence[tuple[str, np.ndarray]], path: str | os.PathLike, *,
    title: str | None = None, error_max: float | None = None, dpi: int = 80,
) -> Path:
    """One figure: centre view, GT, then each labelled map; a second row of |error| maps when GT exists.

    All disparity panels share one colour scale (the GT's range, else the maps' 1-99 percentiles), and
    all error panels share another (0 .. `error_max`, default the 98th percentile of all errors, at
    least 0.07 px).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from iimdepth.io.atomic import atomic_path

    gt = lf.disparity
    panels = ([("ground truth", gt)] if gt is not None else []) + list(maps)
    if gt is not None:
        fin = gt[np.isfinite(gt)]
        lo, hi = float(fin.min()), float(fin.max())
    else:
        vals = np.concatenate([m[np.isfinite(m)].ravel() for _, m in maps]) if maps else np.zeros(1)
        lo, hi = (float(v) for v in np.percentile(vals, [1, 99]))
    if hi <= lo:
        hi = lo + 1e-6
    errs = []
    if gt is not None:
        errs = [np.abs(m - gt) for _, m in maps]
        if error_max is None:
            allv = np.concatenate([e[np.isfinite(e)].ravel() for e in errs]) if errs else np.zeros(1)
            error_max = max(0.07, float(np.percentile(allv, 98))) if allv.size else 0.07
    ncols = 1 + len(panels)
    nrows = 2 if (gt is not None and maps) else 1
    fig, axes = plt.subplots(nrows, ncols, figsize=(2.4 * ncols, 2.5 * nrows + 0.4), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    cv = lf.centre_view
    axes[0, 0].imshow(cv[..., 0] if cv.shape[-1] == 1 else cv, cmap="gray" if cv.shape[-1] == 1 else None)
    axes[0, 0].set_title("centre view", fontsize=8)
    im = None
    for j, (label, m) in enumerate(panels, start=1):
        im = axes[0, j].imshow(m, cmap="viridis", vmin=lo, vmax=hi)
        axes[0, j].set_title(label, fontsize=8)
    if im is not None:
        fig.colorbar(im, ax=list(axes[0]), fraction=0.02, pad=0.01, label="disparity (px)")
    if nrows == 2:
        off = 2  # centre view and GT columns have no error panel
        eim = None
        for j, ((label, _), e) in enumerate(zip(maps, errs)):
            eim = axes[1, off + j].imshow(e, cmap="magma", vmin=0.0, vmax=error_max)
            axes[1, off + j].set_title(f"|error| {label}", fontsize=8)
        if eim is not None:
            fig.colorbar(eim, ax=list(axes[1]), fraction=0.02, pad=0.01, label="|error| (px)")
    if title:
        fig.suptitle(title, fontsize=9)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return Path(path)


def sparsification_figure(rows: Sequence[Row], path: str | os.PathLike, *, title: str | None = None,
                          dpi: int = 80) -> Path:
    """BadPix(0.07) and MSE x100 of the pixels kept against the fraction removed, least confident first,
    one line per row with a curve (`Row.sparsification`), its oracle dotted in the same colour."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from iimdepth.io.atomic import atomic_path

    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6))
    for i, r in enumerate(r for r in rows if r.sparsification):
        sp, colour = r.sparsification, f"C{i % 10}"
        x = 100.0 * np.asarray(sp["removed"])
        for ax, key in zip(axes, ("badpix", "mse_x100")):
            ax.plot(x, sp[key], color=colour, label=f"{r.label} (AUSE {sp['ause_' + key]:.2f})")
            ax.plot(x, sp[f"oracle_{key}"], color=colour, linestyle=":", linewidth=1)
    for ax, label in zip(axes, ("BadPix 0.07 of the pixels kept (%)", "MSE x100 of the pixels kept")):
        ax.set_xlabel("pixels removed, least confident first (%)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=7)
    fig.suptitle((title + ": " if title else "") + "sparsification (dotted: oracle order)", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return Path(path)


def write_results(
    ev: Evaluation, out_dir: str | os.PathLike, *, figures: bool = True, dpi: int = 80
) -> dict[str, Path]:
    """Write results.md / results.csv / results.json and ``figure_<scene>.png`` into `out_dir`, as one
    result folder (`iimdepth.io.atomic.atomic_dir`: an earlier result there is replaced whole, a folder
    holding other files is refused)."""
    from iimdepth.io.atomic import atomic_dir, check_result_dir, write_text_atomic

    out = check_result_dir(out_dir)
    written: dict[str, Path] = {}
    md = "# Evaluation\n\n" + markdown_table(ev.rows)
    md += (
        f"\nMetrics ignore a {ev.settings.get('border')} px border. MSE x100, RMSE and BadPix need ground "
        "truth; DE (bits) and PSD are of the 8-bit disparity map (for microscope captures the same as of the "
        "depth map, which is linear in disparity; run's metrics.json gives the depth map's). Runtime: "
        "wall-clock seconds of the method (plus the WMF for WMF rows); CPU: process CPU seconds over all "
        "threads (less sensitive to other load on the machine). held-out MAE: `iimdepth.consistency` (no "
        "ground truth), the mean absolute difference to the centre view of the views the method did not "
        "read, warped with its map (the "
        "ground-truth row: with the first method's star). BadPix 0.07, 80 % most confident: of the pixels "
        "whose confidence is in the top 80 % (methods that give one).\n"
    )
    from iimdepth.models.inference import describe_weights

    for name, w in (ev.settings.get("networks") or {}).items():
        md += f"\nNetwork of {name}: {_md_cell(describe_weights(w))}.\n"
    per_scene = ev.settings.get("scene_settings") or {}
    if per_scene:
        md += "\nPer scene: " + "; ".join(
            f"{_md_cell(n)}: WMF radius {v['wmf_radius'] if v.get('wmf_radius') else 'off'}, star interval "
            + ", ".join(f"{m} {k if k is not None else '–'}" for m, k in (v.get("intervals") or {}).items())
            for n, v in per_scene.items()) + ".\n"
    md += _baseline_section(ev.rows)
    md += _rank_section(ev.rows)
    failures = ev.settings.get("failures") or []
    if failures:
        md += "\n## Failed\n\n" + "".join(
            f"- {_md_cell(f['scene'])}{' / ' + f['method'] if f.get('method') else ''}: {_md_cell(f['error'])}\n"
            for f in failures)
    with atomic_dir(out, overwrite=True, manifest=True) as tmp:
        written["markdown"] = write_text_atomic(tmp / "results.md", md)
        written["csv"] = write_text_atomic(tmp / "results.csv", csv_text(ev.rows))
        written["json"] = write_text_atomic(tmp / "results.json", json_text(ev))
        if figures:
            used: set[str] = set()
            for name, lf in ev.scenes.items():
                maps = [(r.label, r.disparity) for r in ev.rows
                        if r.scene == name and r.method != GT_ROW and r.disparity is not None]
                safe = base = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
                k = 2
                while safe in used:  # "a b" and "a_b" would share a figure file, the second one replacing it
                    safe, k = f"{base}-{k}", k + 1
                used.add(safe)
                written[f"figure:{name}"] = figure_grid(lf, maps, tmp / f"figure_{safe}.png", title=name, dpi=dpi)
                curves = [r for r in ev.rows if r.scene == name and r.sparsification]
                if curves:
                    written[f"sparsification:{name}"] = sparsification_figure(
                        curves, tmp / f"sparsification_{safe}.png", title=name, dpi=dpi)
    return {k: out / Path(v).name for k, v in written.items()}
