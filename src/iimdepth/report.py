"""``report.html``: one self-contained page (figures embedded as base64 PNG) with every number of a run.

`build_report` turns the metrics dict of `iimdepth.pipeline.run` (what ``metrics.json`` holds) and the
figure files of its output folder into HTML; `write_report` writes it atomically. Nothing is fetched
from the network and no file outside the page is referenced, so the page can be mailed or archived.
"""

from __future__ import annotations

import base64
import html
import json
import os
from pathlib import Path
from typing import Any

from iimdepth.errors import InputError
from iimdepth.io.atomic import write_text_atomic

__all__ = ["build_report", "write_report", "FIGURES", "PAPER_TABLE2"]

#: (file in the output folder, caption), in page order; missing files are left out.
FIGURES: tuple[tuple[str, str], ...] = (
    ("centre_view.png", "Centre view (the 2-D image the colours come from; dark-field clouds get it "
                        "contrast-stretched)"),
    ("disparity_raw_colour.png", "Disparity, method output (px per view step; one colour scale for the "
                                 "disparity figures: 0.5-99.5 percentiles of them all)"),
    ("disparity_colour.png", "Disparity after the weighted median filter (px per view step, the same scale)"),
    ("gt_disparity_colour.png", "Ground-truth disparity (px per view step, the same scale)"),
    ("depth_colour.png", "Depth from the optics"),
    ("confidence_colour.png", "Confidence of the method's disparity (0..1; higher: more likely right)"),
    ("consistency_map_colour.png", "Held-out views against the centre view, per pixel (mean |difference|, "
                                   "0..1; no ground truth needed)"),
    ("consistency_views.png", "Held-out views against the centre view, per view"),
    ("render_top.png", "Dense point cloud, top view"),
    ("render_oblique.png", "Dense point cloud, oblique view"),
    ("render_side.png", "Dense point cloud, side view"),
)

#: The paper's Table 2 (proposed method) for orientation: DE of the depth image and PSD (dB) of the
#: rendered reconstruction, the 2-D image and the centre view, per specimen.
PAPER_TABLE2 = {
    "gear": {"de": 6.47, "psd_reconstruction": 6.28, "psd_2d": 6.64, "psd_centre_view": 5.41},
    "microchip": {"de": 6.41, "psd_reconstruction": 6.03, "psd_2d": 6.81, "psd_centre_view": 5.66},
    "seedpod": {"de": 6.82, "psd_reconstruction": 5.95, "psd_2d": 6.88, "psd_centre_view": 5.04},
}

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1100px;
color:#222;line-height:1.4;padding:0 1em}
h1{font-size:1.5em;margin-bottom:.2em} h2{font-size:1.15em;border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:1.6em}
.sub{color:#666;margin-top:0} table{border-collapse:collapse;margin:.5em 0;font-size:.92em}
td,th{border:1px solid #ddd;padding:.25em .6em;text-align:left;vertical-align:top} th{background:#f5f5f5}
td.num{text-align:right;font-variant-numeric:tabular-nums}
.grid{display:flex;flex-wrap:wrap;gap:14px} figure{margin:0;max-width:100%} figure img{max-width:100%;height:auto;
border:1px solid #eee;image-rendering:auto} figcaption{font-size:.85em;color:#555;max-width:420px}
pre{background:#f7f7f7;padding:.6em;overflow:auto;font-size:.85em}
.warn{background:#fff4e5;border:1px solid #f0b35a;padding:.3em .9em;margin:.8em 0}
"""


def _esc(x: Any) -> str:
    return html.escape(str(x))


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return _esc(v)
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, dict):
        return "; ".join(f"{_esc(k)}={_fmt(x)}" for k, x in v.items())
    return _esc(v)


def _table(rows: list[tuple[str, Any]], head: tuple[str, str] | None = None) -> str:
    out = ["<table>"]
    if head:
        out.append(f"<tr><th>{_esc(head[0])}</th><th>{_esc(head[1])}</th></tr>")
    for k, v in rows:
        cls = ' class="num"' if isinstance(v, (int, float)) and not isinstance(v, bool) else ""
        out.append(f"<tr><td>{_esc(k)}</td><td{cls}>{_fmt(v)}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def _png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, None if `data` is not a PNG."""
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def _img_tag(path: Path, caption: str, *, min_width: int = 256, max_width: int = 520) -> str:
    raw = path.read_bytes()
    size = _png_size(raw)
    style = ""
    if size is not None:
        w = size[0]
        if w < min_width:  # tiny microscope views: enlarge by an integer factor, pixels kept sharp
            w = w * -(-min_width // w)
            style = f' style="width:{w}px;image-rendering:pixelated"'
        elif w > max_width:
            style = f' style="width:{max_width}px"'
    data = base64.b64encode(raw).decode("ascii")
    return (f'<figure><img alt="{_esc(caption)}"{style} src="data:image/png;base64,{data}">'
            f"<figcaption>{_esc(caption)}</figcaption></figure>")


def _compute_line(compute: dict) -> str:
    """metrics.json's ``compute`` in one line: where a network ran (`iimdepth.compute.describe`) and its
    weights file, or the CPU of a method without one."""
    from iimdepth.compute import describe

    if not compute:
        return "–"
    if not compute.get("network"):
        return f"no network; CPU {compute.get('cpu', '')} ({', '.join(compute.get('cpu_flags') or [])})"
    return f"{describe(compute)}; weights {(compute.get('weights') or {}).get('file', '')}"


def _wmf_line(wmf: dict) -> str:
    """``on (radius 7, sigma 25.5 grey levels)`` or ``off``."""
    if not wmf.get("applied"):
        return "off"
    return f"on (radius {_fmt(wmf.get('radius'))} px, guide sigma {_fmt(wmf.get('sigma'))} grey levels)"


def _range_line(method: dict) -> str | None:
    """The disparity range the method searched where it was set (by the user or the capture default)."""
    given = (method.get("options") or {}).get("disparity_range")
    default = (method.get("defaults_for_captures") or {}).get("disparity_range")
    rng, why = (given, "given") if given else (default, "the default on captures") if default else (None, "")
    return f"{_fmt(rng[0])} .. {_fmt(rng[1])} ({why})" if rng and len(rng) == 2 else None


def _left_out_line(pc: dict) -> str:
    """How many pixels the point clouds leave out, and by which rule."""
    why = (f"below {_fmt(pc.get('min_signal'))} of the way from background to signal"
           f"{' (dark-field input)' if pc.get('dark_field') else ''}")
    return (f"{_fmt(pc.get('pixels_left_out'))} ({why}; below --min-confidence where given; "
            f"{_fmt(pc.get('pixels_without_depth') or 0)} without depth)")


def build_report(result: dict, figure_dir: str | os.PathLike | None = None) -> str:
    """The HTML page for one run.

    Parameters
    ----------
    result : dict
        The metrics of `iimdepth.pipeline.run` (the content of ``metrics.json``).
    figure_dir : path, optional
        Folder holding the `FIGURES` files; those present are embedded.
    """
    from iimdepth.models.inference import describe_weights

    if not isinstance(result, dict):
        raise InputError(f"result must be a dict of run metrics, got {type(result).__name__}")
    inp = result.get("input", {})
    method = result.get("method", {})
    optics = result.get("optics", {})
    m = result.get("metrics", {})
    pc = result.get("point_cloud", {})
    searched = _range_line(method)
    unit = optics.get("unit", "")
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>iimdepth report: {_esc(Path(str(inp.get('path', ''))).name)}</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>iimdepth report: {_esc(Path(str(inp.get('path', ''))).name or 'run')}</h1>",
        f"<p class='sub'>input <code>{_esc(inp.get('path', ''))}</code> ({_esc(inp.get('kind', ''))}"
        f"{', the bundled sample' if inp.get('bundled_default') else ''}); method <b>{_esc(method.get('name', ''))}</b>"
        f" ({_esc(method.get('choice', ''))}); iimdepth {_esc(result.get('iimdepth_version', ''))}</p>",
        *([("<div class='warn'><b>Warnings</b><ul>" + "".join(f"<li>{_esc(w)}</li>" for w in inp["warnings"])
             + "</ul></div>")] if inp.get("warnings") else []),
        "<h2>Summary</h2>",
        _table([
            ("views (rows x columns)", " x ".join(str(x) for x in inp.get("grid", []))),
            ("view size (H x W px)", " x ".join(str(x) for x in inp.get("size", []))),
            ("star", f"{method.get('n_views', '')} views per direction at interval {method.get('interval', '')}"),
            ("weighted median filter", _wmf_line(result.get("wmf") or {})),
            *([("searched disparity range (px per view step)", searched)] if searched else []),
            ("optics", f"{optics.get('name', optics.get('kind', ''))} ({optics.get('source', '')})"),
            (f"depth range [{unit}]", f"{_fmt(result.get('depth', {}).get('min'))} .. "
                                      f"{_fmt(result.get('depth', {}).get('max'))}"),
            (f"depth mean / median [{unit}]", f"{_fmt(result.get('depth', {}).get('mean'))} / "
                                              f"{_fmt(result.get('depth', {}).get('median'))}"),
            ("compute", _compute_line(result.get("compute") or {})),
            *([("network weights", describe_weights(result["compute"]["weights"]))]
              if (result.get("compute") or {}).get("weights") else []),
            ("points / dense points", f"{_fmt(pc.get('points'))} / {_fmt(pc.get('dense_points'))} "
                                      f"({_fmt(pc.get('densify_ratio'))}x)"),
            *([("pixels left out of the clouds", _left_out_line(pc))] if pc.get("pixels_left_out") else []),
            ("render depth exaggeration", pc.get("render_z_exaggeration")),
        ]),
        "<h2>Figures</h2><div class='grid'>",
    ]
    if figure_dir is not None:
        fd = Path(figure_dir)
        for name, caption in FIGURES:
            if name == "depth_colour.png":
                caption = (f"{caption} [{unit}] (colours: its 0.5-99.5 percentiles)" if optics.get("kind") != "pixels" else
                           "Depth without optics: the negated disparity [px] (give --optics for micrometres)")
            if name.startswith("render_"):
                caption = f"{caption} (depth x{_fmt(pc.get('render_z_exaggeration', 1))})"
            if (fd / name).is_file():
                parts.append(_img_tag(fd / name, caption))
    parts.append("</div>")
    parts.append("<h2>No-reference metrics (the paper's Table 2)</h2>")
    parts.append(_table([
        ("discrete entropy of the depth image (bits, 8-bit)", m.get("discrete_entropy_depth")),
        ("discrete entropy before the filter", m.get("discrete_entropy_depth_raw")),
        ("PSD of the centre view (mean log10 |F|^2)", m.get("psd_centre_view")),
        ("PSD of the rendered reconstruction (top view)", m.get("psd_render_top")),
        *[(f"PSD of the {k} render", v) for k, v in (m.get("psd_renders") or {}).items() if k != "top"],
    ], head=("metric", "value")))
    parts.append("<p class='sub'>For orientation, the paper's values for its proposed method: " + "; ".join(
        f"{k}: DE {v['de']}, PSD reconstruction {v['psd_reconstruction']}, centre view {v['psd_centre_view']}"
        for k, v in PAPER_TABLE2.items()) + " (other specimens, optics and image sizes: not comparable "
        "number for number).</p>")
    cons = result.get("consistency")
    if cons:
        parts.append("<h2>Quality without ground truth</h2>")
        parts.append("<p class='sub'>The views the method did not read, warped onto the centre view with the "
                     "filtered disparity: the mean absolute difference (intensity 0..1) over the pixels that "
                     "carry signal, leaving out those the map itself hides in a view. Lower is better; it "
                     "compares methods on one input (a textureless region matches whatever its depth).</p>")
        rows = [("held-out views MAE (filtered disparity)", cons.get("heldout_views_mae")),
                ("held-out views MAE (method output)", cons.get("heldout_views_mae_raw")),
                ("views read / held out", f"{_fmt(cons.get('views_read'))} / {_fmt(cons.get('views_held_out'))}"),
                *([("pixels scored", cons.get("pixels"))] if cons.get("heldout_views_mae") is not None else []),
                ("fraction hidden by the map (occlusion)", cons.get("occluded_fraction"))]
        if cons.get("reason"):
            rows.append(("not scored because", cons["reason"]))
        parts.append(_table(rows))
    conf = result.get("confidence")
    if conf:
        parts.append(_table([(f"confidence: {k}", v) for k, v in conf.items()]))
    gt = result.get("ground_truth")
    if gt:
        parts.append("<h2>Against ground truth (HCI rules: 15 px border)</h2>")
        keys = sorted({k for v in gt.values() if isinstance(v, dict) for k in v})
        rows = ["<table><tr><th>metric</th>" + "".join(f"<th>{_esc(s)}</th>" for s in gt if isinstance(gt[s], dict))
                + "</tr>"]
        for k in keys:
            rows.append(f"<tr><td>{_esc(k)}</td>" + "".join(
                f"<td class='num'>{_fmt(gt[s].get(k))}</td>" for s in gt if isinstance(gt[s], dict)) + "</tr>")
        rows.append("</table>")
        parts.append("\n".join(rows))
        extras = [(k, v) for k, v in gt.items() if not isinstance(v, dict)]
        if extras:
            parts.append(_table(extras))
    timings = result.get("timings_s", {})
    parts.append("<h2>Timings (s)</h2>")
    rows = [(k, v) for k, v in timings.items() if v is not None]
    if "total" not in timings and rows:  # the report is written before the run's total is known
        rows.append(("sum of the stages above (the report is written after them; metrics.json's total is the "
                     "whole run)", round(sum(v for _, v in rows), 4)))
    parts.append(_table(rows, head=("stage", "seconds")))
    parts.append("<h2>Optics</h2>")
    parts.append(_table([(k, v) for k, v in optics.items() if k != "derived"]
                        + [(f"derived: {k}", v) for k, v in (optics.get("derived") or {}).items()]))
    parts.append("<h2>Settings</h2>")
    parts.append(_table(sorted((result.get("settings") or {}).items())))
    parts.append("<h2>Disparity statistics (px per view step)</h2>")
    parts.append(_table([(f"{k}", v) for k, v in (result.get("disparity_px") or {}).items()]))
    info = {k: v for k, v in inp.items() if k not in ("path", "kind", "grid", "size")}
    if info:
        parts.append("<h2>Input details</h2>")
        parts.append(f"<pre>{_esc(json.dumps(info, indent=2, default=str))}</pre>")
    parts.append("<h2>Files</h2>")
    parts.append(_table(sorted((result.get("outputs") or {}).items())))
    parts.append("</body></html>")
    # a Linux file name need not be UTF-8 (Python holds its bytes as surrogates): shown with U+FFFD instead
    return "\n".join(parts).encode("utf-8", "surrogateescape").decode("utf-8", "replace")


def write_report(path: str | os.PathLike, result: dict, figure_dir: str | os.PathLike | None = None) -> Path:
    """Write `build_report` to `path` atomically."""
    return write_text_atomic(path, build_report(result, figure_dir))
