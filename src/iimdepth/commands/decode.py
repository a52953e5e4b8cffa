"""`iimdepth decode`: a raw integral-imaging capture -> a folder of orthographic views."""

from __future__ import annotations

from pathlib import Path

import click

from iimdepth.errors import InputError


def contact_sheet(lf, *, max_tiles: int = 9, gap: int = 2):
    """A grid image of up to `max_tiles` x `max_tiles` views, taken symmetrically around the centre."""
    import numpy as np

    n_v, n_u = lf.grid
    vc, uc = lf.centre_index

    def pick(n, c):
        if n <= max_tiles:
            return list(range(n))
        half = (max_tiles - 1) // 2
        step = max(1, min(c, n - 1 - c) // half)
        return [c + step * t for t in range(-half, half + 1)]

    vs, us = pick(n_v, vc), pick(n_u, uc)
    h, w = lf.size
    ch = lf.channels
    sheet = np.ones((len(vs) * (h + gap) - gap, len(us) * (w + gap) - gap, ch), np.float32)
    for i, v in enumerate(vs):
        for j, u in enumerate(us):
            sheet[i * (h + gap):i * (h + gap) + h, j * (w + gap):j * (w + gap) + w] = lf.views[v, u]
    top = float(np.percentile(sheet, 99.5)) or 1.0
    return np.clip(sheet / top, 0, 1), (vs, us)


def lens_overlay(frame, lattice, *, lenses: int = 8, zoom: int = 3):
    """RGB uint8: a crop of `frame` around the middle lens, `lenses` lenses wide, enlarged `zoom`
    times, with the fitted lens centres (red crosses) and cell borders (green)."""
    import cv2
    import numpy as np

    grey = frame if frame.ndim == 2 else frame.mean(axis=-1)
    rows, cols = lattice.n_lenses
    cen = lattice.centres()
    mid = cen[rows // 2, cols // 2]
    half = 0.5 * lenses * lattice.pitch
    h, w = grey.shape
    x0, x1 = int(max(0, mid[0] - half)), int(min(w, mid[0] + half))
    y0, y1 = int(max(0, mid[1] - half)), int(min(h, mid[1] + half))
    crop = grey[y0:y1, x0:x1].astype(np.float32)
    lo, hi = np.percentile(crop, [0.5, 99.5])
    img = np.clip((crop - lo) / max(hi - lo, 1e-12), 0, 1)
    img = (cv2.resize(img, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST) * 255).astype(np.uint8)
    rgb = np.ascontiguousarray(np.repeat(img[..., None], 3, axis=-1))
    basis = lattice.basis

    def to_px(p):
        return (int(round((p[0] - x0 + 0.5) * zoom - 0.5)), int(round((p[1] - y0 + 0.5) * zoom - 0.5)))

    for r in range(rows):
        for c in range(cols):
            p = cen[r, c]
            if not (x0 - lattice.pitch <= p[0] <= x1 + lattice.pitch and y0 - lattice.pitch <= p[1] <= y1 + lattice.pitch):
                continue
            corners = [p + basis @ np.array(d) for d in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5))]
            pts = np.array([to_px(q) for q in corners], np.int32)
            cv2.polylines(rgb, [pts], True, (0, 200, 0), 1, cv2.LINE_AA)
            cv2.drawMarker(rgb, to_px(p), (255, 0, 0), cv2.MARKER_CROSS, max(5, 2 * zoom), 1)
    return rgb


@click.command("decode")
@click.argument("capture", type=click.Path(path_type=Path))
@click.option("--white", type=click.Path(path_type=Path), help="White (radiometry / flat-field) frame.")
@click.option("--dark", type=click.Path(path_type=Path), help="Dark frame (sensor bias).")
@click.option("--pitch", type=float, help="Expected lens pitch in px (a hint for the lattice search).")
@click.option("--lattice", "lattice_file", type=click.Path(path_type=Path),
              help="Use this lattice.json (from an earlier decode) instead of fitting one.")
@click.option("--white-level", type=float, help="Sensor full scale, e.g. 4095 for 12-bit data in 16-bit files.")
@click.option("--views", "views_per_lens", type=int, help="Views per lens (default: floor(pitch)).")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Output folder.")
@click.option("--all-views", is_flag=True, help="Keep all views, not only the usable ROI.")
@click.option("--no-balance", is_flag=True, help="Skip the brightness balance between views.")
@click.option("--roi-threshold", type=float, default=0.5, show_default=True,
              help="Usable views keep at least this fraction of the centre view's white level.")
@click.option("--bits", type=click.Choice(["8", "16"]), default="16", show_default=True, help="View PNG depth.")
@click.option("--overwrite", is_flag=True, help="Replace an existing output folder.")
def command(capture, white, dark, pitch, lattice_file, white_level, views_per_lens, out_dir, all_views, no_balance,
            roi_threshold, bits, overwrite):
    """Decode an elemental image array CAPTURE (image file or capture folder) into orthographic views.

    Writes OUT/views (HCI-style folder), OUT/lattice.json, OUT/decode.json, OUT/contact_sheet.png and
    OUT/lens_overlay.png (fitted lens centres on a crop of the white frame). Nothing is written when
    anything fails.
    """
    import numpy as np

    from iimdepth.iim.decode import balance_views, decode, roi
    from iimdepth.iim.grid import Lattice
    from iimdepth.io.atomic import atomic_dir, write_json_atomic
    from iimdepth.io.capture import read_capture
    from iimdepth.io.hci import write_hci
    from iimdepth.io.images import write_image

    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise InputError(f"{out_dir}: already exists (use --overwrite to replace it)")
    if not 0 < roi_threshold <= 1:
        raise InputError(f"--roi-threshold must be in (0, 1], got {roi_threshold}")
    if Path(capture).is_dir():
        from iimdepth.io.inputs import detect_input

        if detect_input(capture) in ("hci", "views"):
            raise InputError(f"{capture}: a folder of light-field views, already decoded; decode takes a raw EIA "
                             f"capture (use 'iimdepth run' or 'iimdepth predict' on views)")
    cap = read_capture(capture, white=white, dark=dark, white_level=white_level)
    given = Lattice.load(lattice_file) if lattice_file is not None else None
    click.echo(f"capture {cap.shape[1]}x{cap.shape[0]} px, white frame: {'yes' if cap.white is not None else 'no'}, "
               f"dark frame: {'yes' if cap.dark is not None else 'no'}", err=True)
    lf = decode(cap, lattice=given, pitch=pitch, views_per_lens=views_per_lens, roi_threshold=roi_threshold,
                progress=True)
    lat = Lattice.from_dict(lf.meta["lattice"])
    click.echo(
        f"lattice: pitch {lat.pitch_x:.3f} x {lat.pitch_y:.3f} px, rotation {lat.rotation_deg:.3f} deg, "
        f"{lat.n_lenses[0]}x{lat.n_lenses[1]} lenses, residual {lat.residual_px:.2f} px; "
        f"{lf.grid[0]}x{lf.grid[1]} views ({'exact reshape' if lf.meta['exact'] else 'resampled'}), "
        f"usable {lf.meta['roi_views']}x{lf.meta['roi_views']}, star interval {lf.meta['star_interval']}",
        err=True,
    )
    if not no_balance:
        lf = balance_views(lf)
    kept = lf if all_views else roi(lf)
    summary = {k: v for k, v in lf.meta.items() if k not in ("lattice",)}
    summary["written_views"] = list(kept.grid)
    frame = cap.white if cap.white is not None else cap.eia
    params = {
        "intrinsics": {"focal_length_mm": 0.0, "sensor_size_mm": 0.0},
        "extrinsics": {"baseline_mm": 0.0, "focus_distance_m": 0.0},
        "meta": {"kind": "iim-decoded", "note": "orthographic views of an integral-imaging capture; "
                 "depth from disparity needs the microscope optics, not these camera fields"},
        "iim": {"pitch_x_px": lat.pitch_x, "pitch_y_px": lat.pitch_y, "rotation_deg": lat.rotation_deg,
                "views_per_lens": lf.grid[0], "roi_views": lf.meta["roi_views"],
                "star_interval": lf.meta["star_interval"]},
    }
    # The emptiness/--overwrite check above already ran; the folder is replaced whole or not at all.
    with atomic_dir(out_dir, overwrite=True) as tmp:
        write_hci(kept.with_views(np.ascontiguousarray(kept.views)), tmp / "views", params=params, bits=int(bits))
        lat.save(tmp / "lattice.json")
        write_json_atomic(tmp / "decode.json", summary)
        sheet, _ = contact_sheet(kept)
        write_image(tmp / "contact_sheet.png", sheet)
        write_image(tmp / "lens_overlay.png", lens_overlay(frame, lat))
    click.echo(f"wrote {out_dir}", err=False)
