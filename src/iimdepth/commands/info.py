"""`iimdepth info PATH`: what a path holds (views, size, GT range, cfg fields; image, PFM or weights facts)."""

from __future__ import annotations

from pathlib import Path

import click

from iimdepth.commands import VIEW_PATTERN_HELP


def _range(a) -> str:
    import numpy as np

    finite = np.isfinite(a)
    f = a[finite]
    if f.size == 0:
        return "no finite values"
    missing = a.size - f.size
    rest = f"; {missing:,} of {a.size:,} values NaN or infinite" if missing else ""
    return f"{f.min():.4g} .. {f.max():.4g} (mean {f.mean():.4g}{rest})"


def _num(v, spec: str = ".4g") -> str:
    """A number of a record as people read it (4 significant digits, or `spec`), anything else as it is."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        try:
            return format(v, spec)
        except OverflowError:  # a 400-digit integer (valid JSON) is no float
            pass
    return str(v)[:80]


def _describe_decode_record(path: Path) -> list[str]:
    """``lattice.json`` / ``decode.json`` of `iimdepth decode`: the lattice, or what the decode did."""
    import json

    from iimdepth.errors import InputError
    from iimdepth.iim.grid import Lattice

    if path.name == "lattice.json":
        lat = Lattice.load(path)
        return [f"kind: lens lattice (iimdepth decode; decode --lattice reuses it): pitch {lat.pitch_x:.3f} x "
                f"{lat.pitch_y:.3f} px, rotation {lat.rotation_deg:.3f} deg, {lat.n_lenses[0]}x{lat.n_lenses[1]} "
                f"lenses, residual {lat.residual_px:.2f} px, image {lat.image_shape[1]}x{lat.image_shape[0]} px"]
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
        n, roi, k = d["views_per_lens"], d["roi_views"], d["star_interval"]
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
        raise InputError(f"{path}: not the decode.json of iimdepth decode ({type(exc).__name__}: {exc})") from None
    frames = d.get("frames") or {}
    # the fields printed below, as decode writes them (a list or a string there was a traceback)
    bad = [f"{key} {value!r}" for key, value, ok in (
        ("views_per_lens", n, isinstance(n, list) and len(n) == 2 and all(_whole(v) for v in n)),
        ("roi_views", roi, _whole(roi)), ("star_interval", k, k is None or _whole(k)),
        ("written_views", d.get("written_views", []),
         isinstance(d.get("written_views", []), list) and all(_whole(v) for v in d.get("written_views", []))),
        ("frames", frames, isinstance(frames, dict)), ("n_star", d.get("n_star", 9), _whole(d.get("n_star", 9))))
        if not ok]
    if bad:
        raise InputError(f"{path}: not the decode.json of iimdepth decode (expected whole numbers and an object of "
                         f"frames; got {'; '.join(bad)[:300]})")
    from iimdepth.iim.decode import describe_star

    star = describe_star(k, d.get("n_star", 9))
    return [f"kind: decode record (iimdepth decode): {n[0]}x{n[1]} views per lens, {roi}x{roi} usable, "
            f"{star}; views written {'x'.join(map(str, d.get('written_views', [])))}; flat field "
            f"{'yes' if d.get('flat_field') else 'no'}, balanced {'yes' if d.get('balanced') else 'no'}",
            f"frames: capture {frames.get('eia')}; white {frames.get('white') or 'none'}; dark "
            f"{frames.get('dark') or 'none'}"]


def _whole(v) -> bool:
    """Whether `v` is a whole number of a JSON record (not a bool)."""
    return isinstance(v, int) and not isinstance(v, bool)


def _describe_metrics(path: Path, *, folder: bool = False) -> list[str]:
    """A run's metrics.json: what it ran on, with which method, and its main figures."""
    import json

    from iimdepth.errors import InputError

    try:
        m = json.loads(path.read_text(encoding="utf-8"))
        inp, method, depth = m["input"], m["method"], m["depth"]
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
        raise InputError(f"{path}: not the metrics.json of an iimdepth run ({type(exc).__name__}: {exc})") from None
    # the parts read below, as run writes them (a string or a list there, edited by hand, was a traceback)
    c, truth = m.get("consistency") or {}, m.get("ground_truth") or {}
    gt = truth.get("raw") if isinstance(truth, dict) else None
    bad = [key for key, value in (("input", inp), ("method", method), ("depth", depth), ("consistency", c),
                                  ("ground_truth", truth), ("ground_truth.raw", gt or {}))
           if not isinstance(value, dict)]
    if bad:
        raise InputError(f"{path}: not the metrics.json of an iimdepth run ({', '.join(bad)}: not a JSON object)")
    lines = [f"kind: {'result folder' if folder else 'metrics.json'} of an iimdepth run ({m.get('status')}, "
             f"iimdepth {m.get('iimdepth_version')})",
             f"input: {inp.get('path')} ({inp.get('kind')}); method {method.get('name')} ({method.get('choice')})",
             f"depth: {_num(depth.get('min'))} .. {_num(depth.get('max'))} {depth.get('unit')}"]
    if c.get("heldout_views_mae") is not None:
        lines.append(f"held-out views MAE: {_num(c['heldout_views_mae'], '.5f')}")
    if gt:
        lines.append("vs GT (raw): " + ", ".join(f"{k} {_num(v, '.4f')}" for k, v in gt.items()))
    return lines


def describe(path: Path, pattern: str | None = None) -> list[str]:
    """Lines describing `path` (a folder of views named by `pattern`, where given); raises InputError for
    what cannot be read."""
    from iimdepth.errors import InputError

    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    from iimdepth.io.images import IMAGE_SUFFIXES
    from iimdepth.io.hci import DECODE_SUMMARY
    from iimdepth.pipeline import METRICS_NAME

    lines: list[str] = [f"path: {path}"]
    if path.is_dir() and (path / METRICS_NAME).is_file():  # a run's result folder: its record, not its PNGs
        return lines + _describe_metrics(path / METRICS_NAME, folder=True)
    if path.is_file() and path.name == METRICS_NAME:
        return lines + _describe_metrics(path)
    if path.is_dir():
        from iimdepth.io.inputs import result_folder

        if result_folder(path) == "predict":  # its disparity map, described as the file is
            return lines + ["kind: result folder of iimdepth predict"] + [
                f"disparity.pfm: {line}" for line in describe(path / "disparity.pfm")[1:]]
    if path.is_file() and path.suffix.lower() == ".ply":
        from iimdepth.io.ply import read_ply

        cloud = read_ply(path)
        return lines + [f"kind: PLY point cloud, {len(cloud):,} points", f"x, y, z: {_range(cloud.points[:, 0])}; "
                        f"{_range(cloud.points[:, 1])}; {_range(cloud.points[:, 2])} {cloud.unit or ''}".rstrip()]
    if path.is_file() and path.name in ("lattice.json", DECODE_SUMMARY):
        return lines + _describe_decode_record(path)
    if path.is_file() and path.suffix.lower() not in (*IMAGE_SUFFIXES, ".pfm", ".safetensors"):
        raise InputError(f"{path}: info does not describe {path.suffix or 'extension-less'} files (it describes "
                         f"light-field folders, captures, run results and their metrics.json, decode's lattice.json "
                         f"and decode.json, images, PFM and OME-TIFF maps, .ply clouds and .safetensors weights)")
    if path.is_dir():
        from iimdepth.io.views import read_lightfield
        from iimdepth.io.inputs import detect_input

        kind = "views" if pattern else detect_input(path)
        if kind == "capture":
            return lines + _describe_capture(path)
        if kind == "batch":  # counted as run_batch counts them: the folder's own white/dark frames are no inputs
            from iimdepth.io.capture import folder_frames
            from iimdepth.io.inputs import batch_items

            from iimdepth.io.views import view_grid_pattern

            own = folder_frames(path)
            items = batch_items(path, exclude=tuple(own.calibration))
            n = len(items)
            shared = ", ".join(f.name for f in own.calibration)
            lines.append(f"kind: a folder of {n} input{'s' * (n != 1)} (`iimdepth run` runs it as a batch)"
                         + (f"; calibration frames shared by its images: {shared}" if shared else ""))
            grid = view_grid_pattern(items) if items and all(i.is_file() for i in items) else None
            if grid:
                lines.append(f"its names form a {grid[1]}x{grid[2]} view grid: if they are the views of one light "
                             f"field, --pattern '{grid[0]}' reads them so (info and run)")
            return lines

        lf = read_lightfield(path, pattern=pattern)
        (n_v, n_u), (h, w) = lf.grid, lf.size
        lines += [
            f"kind: light field ({lf.meta.get('format')})",
            f"views: {n_v} x {n_u} (rows x columns), centre view index {lf.centre_index}",
            f"view size: {w} x {h} px, {lf.channels} channel(s)",
            _star_line(lf),
        ]
        present = lf.views_present
        if not present.all():
            import numpy as np

            from iimdepth.io.hci import star_cams

            extra = len(set(np.flatnonzero(present)) - star_cams(*present.shape))
            which = "the star only" if not extra else f"the star and {extra} more"
            lines.append(f"views present: {int(present.sum())} of {present.size}, {which} (methods that read "
                         f"the star, or the views present, run on it; photometric checks over every view do not)")
        if lf.disparity is not None:
            lines.append(f"GT disparity: {_range(lf.disparity)} px")
        if lf.depth is not None:
            lines.append(f"GT depth: {_range(lf.depth)}")
        for section, values in lf.meta.get("params", {}).items():
            lines.append(f"[{section}] " + ", ".join(f"{k}={v}" for k, v in values.items()))
        return lines
    if path.suffix.lower() == ".safetensors":
        return lines + _describe_weights(path)
    if path.suffix.lower() == ".pfm":
        from iimdepth.io.pfm import read_pfm

        a = read_pfm(path)
        return lines + [f"kind: PFM map, shape {a.shape}", f"values: {_range(a)}"]
    if path.name.lower().endswith((".ome.tif", ".ome.tiff")):
        from iimdepth.io.ome import read_ome_map

        try:
            a, ome = read_ome_map(path)
        except InputError:
            ome = None  # not one 2-D map: described as an image below, which says what the file holds
        if ome is not None and ome.get("unit") is not None:  # a map written by iimdepth (its annotation)
            size = f"{ome['pixel_size_um']:.4g} um per pixel" if ome["pixel_size_um"] else "no physical pixel size"
            return lines + [f"kind: OME-TIFF map of {ome['quantity']}, {a.shape[1]} x {a.shape[0]} px, {size}",
                            f"values: {_range(a)} {ome['unit'] or '(no unit)'}"]
    from iimdepth.io.images import read_raw

    if path.suffix.lower() == ".png" and Path(f"{path}.json").is_file():  # a 16-bit map with its scale beside it
        from iimdepth.io.disparity import read_png16

        m = read_png16(path)
        return lines + [f"kind: 16-bit PNG map with its scale ({path.name}.json), {m.shape[1]} x {m.shape[0]} px",
                        f"values: {_range(m)}"]
    a = read_raw(path)
    h, w = a.shape[:2]
    c = 1 if a.ndim == 2 else a.shape[2]
    return lines + [f"kind: image, {w} x {h} px, {c} channel(s), dtype {a.dtype}",
                    f"values: {_range(a.astype('float64'))}"] + _frames_beside(path)


def _frames_beside(path: Path) -> list[str]:
    """The line on the white and dark frames `run` and `decode` take from beside an image (none if none)."""
    from iimdepth.errors import InputError
    from iimdepth.io.capture import folder_frames
    from iimdepth.pipeline import calibration_frames

    try:
        frames = folder_frames(path.parent)
    except InputError as exc:  # a name that says both white and dark: said, as run would say it
        return [f"as a capture: {exc}"]
    resolved = path.resolve()
    for kind, found in (("white", frames.whites), ("dark", frames.darks)):
        if resolved in (f.resolve() for f in found):
            return [f"by its name a {kind} frame: run and decode calibrate the captures beside it with it"]
    white, dark, notes = calibration_frames(path, frames=frames)  # the folder read once
    if white is None and dark is None:
        return [f"as a capture: {note}" for note in notes]
    found = " and ".join(f"{kind} frame {Path(f).name}" for kind, f in (("white", white), ("dark", dark)) if f)
    return [f"as a capture: run and decode take the {found} beside it (--white/--dark choose others)"]


def _star_line(lf) -> str:
    """The paper's 9-view star on this grid: its largest interval, or the largest star that fits."""
    k = lf.max_star_interval(9)
    if k >= 1:
        return f"largest star interval for 9 views: {k}"
    n = lf.largest_star()
    if n < 3:
        return f"star: none fits a {lf.grid[0]}x{lf.grid[1]} view grid (a star needs at least 3x3 views)"
    return (f"star: 9 views per direction do not fit a {lf.grid[0]}x{lf.grid[1]} view grid; --views {n} (or fewer, "
            f"odd) reads a smaller star (methods with an n_views option; the networks read 9)")


def _describe_capture(path: Path) -> list[str]:
    """A raw capture folder: the frames it is made of, their size and the sensor's full scale."""
    from iimdepth.io.capture import read_capture
    from iimdepth.pipeline import capture_optics

    cap = read_capture(path)
    h, w = cap.shape
    src = cap.meta.get("source", {})
    c = 1 if cap.eia.ndim == 2 else cap.eia.shape[2]
    optics, optics_file = capture_optics(cap, path)
    return [f"kind: raw capture (EIA), {w} x {h} px, {c} channel(s), full scale {cap.white_level:g}",
            f"EIA: {src.get('eia')}", f"white frame: {src.get('white') or 'none'}",
            f"dark frame: {src.get('dark') or 'none'}", f"EIA values: {_range(cap.eia)}",
            f"optics: {_optics_line(optics)}" + (f" (from {optics_file})" if optics_file else "")] + _capture_gt(cap)


def _capture_gt(cap) -> list[str]:
    """The line on a simulated capture's ground truth and traits (none for a real capture)."""
    if cap.disparity is None:
        return []
    import numpy as np

    gt = cap.disparity  # NaN where there is none (dark backgrounds)
    line = (f"ground truth: decoded centre view, {gt.shape[1]} x {gt.shape[0]}, {_range(gt)} px "
            f"per view step on {100 * np.isfinite(gt).mean():.0f} % of the pixels")
    t = cap.meta.get("traits")
    if t:
        try:
            line += (f"; traits of seed {t['seed']}: {t['family']}, {t['usable_views']} of {t['views_per_lens']} views "
                     f"usable, pitch {float(t['simulate']['pitch'][0]):.2f} px")
        except (KeyError, TypeError, IndexError, ValueError, OverflowError):  # a record edited by hand: said, not a traceback
            line += "; traits: unreadable (meta.traits of capture.json is not what iimdepth synth writes)"
    return [line]


def _optics_line(optics) -> str:
    if optics is None:
        return "none found (depth in pixels unless --optics is given)"
    if getattr(optics, "kind", "") != "iim":
        return optics.name
    return (f"{optics.name}: pitch {optics.pitch_um:g} um, f_MLA {optics.f_mla_um:g} um, "
            f"{optics.objective_magnification:g}x, n {optics.medium_index:g}, {optics.lens_pitch_px:.2f} px per lens, "
            f"{optics.lateral_um_per_px:.3g} um per view pixel")


def _describe_weights(path: Path) -> list[str]:
    """Network, options, trainable parameters (of the model the file builds) and its training record."""
    from iimdepth.models.comparison import count_parameters
    from iimdepth.models.inference import load_weights, read_weights_info

    info = read_weights_info(path)
    if info.get("model") == "refiner":  # not a star network: the refiner of refined-cv
        from iimdepth.models.refiner import load_refiner

        model = load_refiner(path)
    else:
        model = load_weights(path)  # checks that the tensors fit the recorded model
    opts = ", ".join(f"{k}={v}" for k, v in sorted(info.get("options", {}).items())) or "defaults"
    lines = [f"kind: network weights ({info.get('dtype', 'float32')}), model {info['model']!r} ({opts})",
             f"trainable parameters: {count_parameters(model):,}"]
    ref = info.get("training") or {}
    if info.get("model") == "refiner" and ref:
        val = ref.get("validation") or {}
        lines.append(f"refines: {ref.get('base', 'cost-volume')} estimates (method refined-cv); trained: config "
                     f"{ref.get('config')}, step {ref.get('step')}, {len(ref.get('train_scenes', []))} scenes")
        if val.get("val_mse_x100") is not None:
            lines.append(f"validation ({len(ref.get('validation_scenes', []))} scenes): MSE x100 {val['val_mse_x100']:.3f} "
                         f"(base {val.get('base_val_mse_x100', float('nan')):.3f}), BadPix(0.07) "
                         f"{val.get('val_badpix_0.07', float('nan')):.2f} % (base {val.get('base_val_badpix_0.07', float('nan')):.2f} %)")
    tr = info.get("trained") or {}
    if tr:
        lines.append(f"trained: config {tr.get('config')} (digest {tr.get('config_digest')}), epoch {tr.get('epoch')}, "
                     f"step {tr.get('global_step')}, {float(tr.get('wall_s', 0)) / 60:.1f} min on {tr.get('world_size')} "
                     f"process(es)")
        last = tr.get("last_log") or {}
        if last.get("val_mse_x100") is not None:
            lines.append(f"last validation: MSE x100 {last['val_mse_x100']:.2f}, BadPix(0.07) "
                         f"{last.get('val_badpix_0.07', float('nan')):.2f} % (epoch {last.get('epoch')})")
    return lines


def describe_compute() -> list[str]:
    """The compute path the networks take on this machine (`iimdepth.compute`), in a few lines."""
    from iimdepth import __version__
    from iimdepth.compute import compute_path, describe, why_not_bf16

    import torch

    path = compute_path()
    lines = [f"iimdepth {__version__}", f"compute: {describe(path)}",
             f"cpu: {path['cpu']} ({path['machine']}), flags: {', '.join(path['cpu_flags']) or 'none of note'}"]
    if path["precision"] != "bf16":
        lines.append(f"bf16: not used ({why_not_bf16(torch.device(path['device']))})")
    from iimdepth.models.inference import choose_weights

    weights, why = choose_weights("auto", path["device"])
    lines.append(f"network weights: {weights.name} ({why})")
    return lines


@click.command("info")
@click.argument("path", type=click.Path(path_type=Path), required=False)
@click.option("--pattern", default=None, help=VIEW_PATTERN_HELP)
def command(path: Path | None, pattern: str | None) -> None:
    """Describe what PATH holds: a light-field folder, a raw capture (image or folder), a run's result
    folder or metrics.json, an image, a PFM, 16-bit PNG or OME-TIFF map, a .ply cloud or network weights.

    Without PATH: the version and the compute path (device, precision, CPU instruction set) that the
    networks use on this machine; with PATH it ends with the compute line."""
    if path is not None:
        for line in describe(path, pattern):
            click.echo(line)
        from iimdepth.compute import compute_path, describe as describe_path

        click.echo(f"compute: {describe_path(compute_path())}")
        return
    for line in describe_compute():
        click.echo(line)
