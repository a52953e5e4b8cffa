"""`iimdepth decode`: a raw integral-imaging capture -> a folder of orthographic views."""

from __future__ import annotations

from pathlib import Path

import click

from iimdepth.commands import OutFolder, quiet_option
from iimdepth.iim.decode import BALANCE_MODES
from iimdepth.errors import InputError


@click.command("decode")
@click.argument("capture", type=click.Path(path_type=Path))
@click.option("--white", type=click.Path(path_type=Path), help="White (radiometry / flat-field) frame.")
@click.option("--dark", type=click.Path(path_type=Path), help="Dark frame (sensor bias).")
@click.option("--pitch", type=float, help="Expected lens pitch in px (a hint for the lattice search).")
@click.option("--lattice", "lattice_file", type=click.Path(path_type=Path),
              help="Use this lattice.json (from an earlier decode) instead of fitting one.")
@click.option("--white-level", type=float, help="Sensor full scale, e.g. 4095 for 12-bit data in 16-bit files.")
@click.option("--views", "views_per_lens", type=int, help="Views per lens (default: floor(pitch)).")
@click.option("--out", "out_dir", required=True, type=OutFolder(path_type=Path), help="Output folder.")
@click.option("--all-views", is_flag=True, help="Keep all views, not only the usable ROI.")
@click.option("--balance", type=click.Choice(BALANCE_MODES), default="auto", show_default=True,
              help="Brightness balance between views ('auto': only when there is no white frame, as in run).")
@click.option("--no-balance", is_flag=True, help="The same as --balance off.")
@click.option("--roi-threshold", type=float, default=0.5, show_default=True,
              help="Usable views keep at least this fraction of the centre view's white level.")
@click.option("--bits", type=click.Choice(["8", "16"]), default="16", show_default=True, help="View PNG depth.")
@click.option("--overwrite", is_flag=True, help="Replace an existing output folder.")
@quiet_option
def command(capture, white, dark, pitch, lattice_file, white_level, views_per_lens, out_dir, all_views, balance,
            no_balance, roi_threshold, bits, overwrite, quiet):
    """Decode an elemental image array CAPTURE (image file or capture folder) into orthographic views.

    Writes OUT/views (HCI-style folder), OUT/lattice.json, OUT/decode.json, OUT/contact_sheet.png and
    OUT/lens_overlay.png (fitted lens centres on a crop of the white frame). Nothing is written when
    anything fails.
    """
    import numpy as np

    from iimdepth.iim.decode import balance_views, decode, describe_star, roi, wants_balance
    from iimdepth.iim.figures import lens_overlay, view_grid_sheet
    from iimdepth.iim.grid import Lattice
    from iimdepth.io.atomic import (atomic_dir, check_output_dir, check_output_spares, clean_stale_parts,
                                    write_json_atomic)
    from iimdepth.io.capture import read_capture
    from iimdepth.io.hci import DECODE_SUMMARY, write_hci
    from iimdepth.io.images import write_image

    out_dir = check_output_dir(out_dir, what="--out folder")
    check_output_spares(out_dir, (capture, white, dark, lattice_file), what="--out folder")
    clean_stale_parts(out_dir)  # what a killed decode left beside it
    if out_dir.exists() and not overwrite and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise InputError(f"{out_dir}: already exists (use --overwrite to replace it)")
    if not 0 < roi_threshold <= 1:
        raise InputError(f"--roi-threshold must be in (0, 1], got {roi_threshold}")
    if Path(capture).is_dir():
        from iimdepth.io.inputs import detect_input

        if detect_input(capture) in ("hci", "views"):
            raise InputError(f"{capture}: a folder of light-field views, already decoded; decode takes a raw EIA "
                             f"capture (use 'iimdepth run' or 'iimdepth predict' on views)")
    if no_balance and balance == "on":  # before the decode (it was refused after the whole lattice fit)
        raise InputError("--no-balance and --balance on contradict each other")
    from iimdepth.pipeline import calibration_frames, capture_optics

    # an image file takes the white and dark frames beside it, as run does (decode went without them)
    white, dark, frame_notes = calibration_frames(Path(capture), white, dark)
    if frame_notes:
        import warnings

        from iimdepth.errors import InputWarning

        for note in frame_notes:
            warnings.warn(note, InputWarning, stacklevel=2)
    cap = read_capture(capture, white=white, dark=dark, white_level=white_level)

    optics, optics_file = capture_optics(cap, Path(capture) if Path(capture).is_dir() else Path(capture).parent)
    given = Lattice.load(lattice_file) if lattice_file is not None else None
    def frame(kind: str, image) -> str:  # the file's name where it was one (an array given from Python: 'yes')
        src = cap.meta["source"].get(kind)
        return "none" if image is None else Path(src).name if src else "yes"

    click.echo(f"capture {cap.shape[1]}x{cap.shape[0]} px, white frame: {frame('white', cap.white)}, "
               f"dark frame: {frame('dark', cap.dark)}; optics: "
               f"{optics.name if optics is not None else 'none found'}", err=True)
    lf = decode(cap, lattice=given, pitch=pitch, views_per_lens=views_per_lens, roi_threshold=roi_threshold,
                progress=not quiet)
    lat = Lattice.from_dict(lf.meta["lattice"])
    if cap.white is not None and lattice_file is None:  # as run checks it: a white frame of another setup
        from iimdepth.pipeline import warn_white_frame_offset

        warn_white_frame_offset(cap.eia, lat, capture)
    click.echo(
        f"lattice: pitch {lat.pitch_x:.3f} x {lat.pitch_y:.3f} px, rotation {lat.rotation_deg:.3f} deg, "
        f"{lat.n_lenses[0]}x{lat.n_lenses[1]} lenses, residual {lat.residual_px:.2f} px; "
        f"{lf.grid[0]}x{lf.grid[1]} views ({'exact reshape' if lf.meta['exact'] else 'resampled'}), "
        f"usable {lf.meta['roi_views']}x{lf.meta['roi_views']}, "
        + describe_star(lf.meta["star_interval"], lf.meta["n_star"]),
        err=True,
    )
    _warn_if_too_few_views(lf.meta["roi_views"], lf.meta["n_star"], lf.meta["star_interval"], roi_threshold)
    balanced = wants_balance("off" if no_balance else balance, lf)
    if balanced:
        lf = balance_views(lf)
    kept = lf if all_views else roi(lf)
    summary = {k: v for k, v in lf.meta.items() if k not in ("lattice",)}
    summary["written_views"] = list(kept.grid)
    summary["balanced"] = balanced
    # absolute: the record is read from elsewhere (run on the views, info); and what was asked for
    summary["frames"] = {k: (str(Path(v).resolve()) if v else v)
                         for k, v in ((k, cap.meta["source"].get(k)) for k in ("eia", "white", "dark"))}
    summary["lattice_source"] = (str(Path(lattice_file).resolve()) if lattice_file is not None
                                 else "fitted on the white frame" if cap.white is not None else "fitted on the capture")
    summary["options"] = {"roi_threshold": roi_threshold, "views_per_lens": views_per_lens, "all_views": all_views,
                          "balance": "off" if no_balance else balance, "bits": int(bits), "pitch_hint": pitch}
    summary["optics"] = ({**optics.to_dict(), "file": optics_file} if optics is not None else None)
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
        write_json_atomic(tmp / DECODE_SUMMARY, summary)
        sheet, _ = view_grid_sheet(kept)
        write_image(tmp / "contact_sheet.png", sheet)
        write_image(tmp / "lens_overlay.png", lens_overlay(frame, lat))
    click.echo(f"wrote {out_dir}", err=False)


def _warn_if_too_few_views(usable: int, n_star: int, interval: int, roi_threshold: float) -> None:
    """Say so where the views written cannot give depth as they are: fewer than 3 usable per side, or no
    star of `n_star` views (`run` and `predict` then need a smaller ``--views``). Decode wrote them
    without a word and the next command failed on them."""
    import warnings

    from iimdepth.errors import InputWarning

    if usable < 3:
        warnings.warn(f"only {usable}x{usable} usable views per lens: too few for depth (3 per side at least); "
                      f"lower --roi-threshold (now {roi_threshold:g}) or leave --views at its default", InputWarning,
                      stacklevel=2)
    elif not interval:
        odd = usable if usable % 2 else usable - 1
        warnings.warn(f"no star of {n_star} views fits the {usable}x{usable} usable views: run and predict on the "
                      f"result need --views {odd} or fewer", InputWarning, stacklevel=2)
