"""`iimdepth run [INPUT] --out DIR`: the whole job, from a capture (or views) to depth, clouds and a report."""

from __future__ import annotations

from pathlib import Path

import click

from iimdepth.commands import OutFolder, quiet_option
from iimdepth.iim.decode import BALANCE_MODES


def _parse_option(text: str):
    """``KEY=VALUE`` with VALUE as `parse_option_value` reads it."""
    from iimdepth.commands import parse_option_value
    from iimdepth.errors import InputError

    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key.isidentifier():
        raise InputError(f"--method-option must be KEY=VALUE (e.g. disparity_range=[-1,1]), got {text!r}")
    return key, parse_option_value(value)


@click.command("run")
@click.argument("input_path", metavar="[INPUT]", required=False, type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=OutFolder(path_type=Path),
              help="Output folder (for a folder of captures: one sub-folder per capture).")
@click.option("--white", type=click.Path(path_type=Path), help="White (radiometry / flat-field) frame of a raw capture.")
@click.option("--dark", type=click.Path(path_type=Path), help="Dark frame (sensor bias) of a raw capture.")
@click.option("--optics", help="Optics: a preset (paper-iim, antleg) or a TOML file. Default: found with the input.")
@click.option("--method", help="Depth method (see 'iimdepth evaluate --help' or iimdepth.methods). "
                               "Default: cnn3d2d-cv (the shipped network refined by the star cost volume) for "
                               "view folders (occlusion-cv when the network cannot be loaded), cost-volume for raw "
                               "captures.")
@click.option("-o", "--method-option", "method_options", multiple=True, metavar="KEY=VALUE",
              help="Option for the method, TOML value, e.g. -o disparity_range=[-1,1]. Repeatable.")
@click.option("--wmf/--no-wmf", default=True, show_default=True, help="Weighted median filter guided by the centre view.")
@click.option("--wmf-radius", type=int, help="Filter window radius in px (default: from the view size, 2..7).")
@click.option("--pitch", type=float, help="Lens pitch hint in px for the lattice fit of a raw capture.")
@click.option("--balance", type=click.Choice(BALANCE_MODES), default="auto", show_default=True,
              help="Brightness balance between views ('auto': only when there is no white frame).")
@click.option("--views", "n_views", type=int, default=None,
              help="Star views per direction, read by the method (default 9; a network reads its own fixed "
                   "number and refuses another).")
@click.option("--interval", type=int,
              help="Star view interval (default: the largest that fits; for the networks and epi-st the largest "
                   "within the disparity they were made for, else 1).")
@click.option("--min-signal", type=float,
              help="Leave pixels below this fraction of the way from the background to the 99th percentile "
                   "of the centre view out of the clouds (default: 0.15 for dark-field images, else 0).")
@click.option("--min-confidence", type=float,
              help="Also leave pixels whose confidence (confidence.tif, 0..1) is below this out of the clouds "
                   "(methods that give one: cost-volume, occlusion-cv, cnn3d2d-cv, refined-cv, epi-st).")
@click.option("--densify-levels", type=int, default=None,
              help="Surface-subdivision levels of the dense cloud, 1-3 (2: about 16x the points). Default: 2, or 1 "
                   "where 2 would make more than 8 million points.")
@click.option("--render-size", type=int, default=480, show_default=True, help="Render size in px.")
@click.option("--workers", type=int, default=2, show_default=True, help="Processes for a folder of captures.")
@click.option("--scheduler", default="processes", show_default=True, metavar="processes|dask|tcp://HOST:PORT",
              help="Where a folder of captures runs: this machine's process pool, a Dask LocalCluster of --workers "
                   "processes, or the Dask cluster whose scheduler is at that address (needs iimdepth[dask]).")
@click.option("--force", is_flag=True, help="Batch: redo captures whose output is already complete.")
@click.option("--pattern", default=None, metavar="PATTERN",
              help="File names of the views of INPUT, a folder of views named otherwise than HCI's or "
                   "NAME_RR_CC.png, e.g. 'img-{v}-{u}.png' ({v} row, {u} column, * any text).")
@quiet_option
def command(input_path, out_dir, white, dark, optics, method, method_options, wmf, wmf_radius, pitch, balance,
            n_views, interval, min_signal, min_confidence, densify_levels, render_size, workers, scheduler, force,
            pattern, quiet) -> None:
    """Depth, metric depth, point clouds, renders, metrics.json and report.html for INPUT.

    INPUT is a raw elemental-image-array capture (an image file, with --white/--dark, or a capture
    folder, also napari-LF's with its metadata.txt), a folder of views (HCI or generic), or a folder of
    such inputs (batch: a process pool or a Dask cluster, --scheduler; finished ones skipped,
    --white/--dark shared by every capture). Without INPUT it runs on the small capture bundled with
    the package.

    OUT is replaced whole when the new result is complete (a failure or kill leaves the earlier one);
    a non-empty OUT that is no earlier iimdepth result is refused. Exit codes: 0 done, 2 a user error
    (one line naming the input); a batch: 0 all complete or skipped, 1 some failed (the others
    finish; see OUT/batch.json), 2 refused before any input ran.
    """
    from iimdepth.batch import run_batch
    from iimdepth.io.inputs import detect_input
    from iimdepth.io.views import pattern_from_name
    from iimdepth.pipeline import RunSettings, run

    opts = dict(_parse_option(t) for t in method_options)
    settings = RunSettings(
        method=method, method_options=opts, wmf=wmf, wmf_radius=wmf_radius, optics=optics,
        white=str(white) if white else None, dark=str(dark) if dark else None, pitch=pitch, balance=balance,
        n_views=n_views, interval=interval, min_signal=min_signal, min_confidence=min_confidence,
        densify_levels=densify_levels, render_size=render_size,
        progress=not quiet, pattern=pattern,
    )
    if input_path is not None and pattern is None and detect_input(input_path) == "batch":
        summary = run_batch(input_path, out_dir, settings, workers=workers, force=force, scheduler=scheduler)
        for r in summary["failed"]:
            click.echo(f"FAILED {r['input']}: {r['error']}", err=True)
        left_out = f", {len(summary['ignored'])} left out" if summary.get("ignored") else ""
        click.echo(f"batch: {len(summary['complete'])} complete, {len(summary['skipped'])} skipped, "
                   f"{len(summary['failed'])} failed{left_out}; summary in {Path(out_dir) / 'batch.json'}")
        failed_files = [Path(r["input"]) for r in summary["failed"] if Path(r["input"]).is_file()]
        if len(failed_files) >= 4 and not summary["complete"] and len(failed_files) == len(summary["failed"]):
            click.echo(f"iimdepth: hint: if the {len(failed_files)} images of {input_path} are the views of one light "
                       f"field, name them with --pattern (e.g. --pattern '{pattern_from_name(failed_files[0].name)}')",
                       err=True)
        if summary["failed"]:
            raise SystemExit(1)
        return
    if scheduler != "processes":
        from iimdepth.errors import InputError

        raise InputError(f"--scheduler {scheduler}: applies to a folder of inputs; {input_path or 'the sample'} "
                         f"is one input")
    result = run(input_path, out_dir, settings)
    m = result.metrics
    click.echo(f"{m['input']['path']} -> {result.out_dir}")
    frames = m["input"].get("frames")
    if frames:
        click.echo(f"  capture {frames['eia']}; white frame {frames['white'] or 'none'}; dark frame "
                   f"{frames['dark'] or 'none'}")
    click.echo(f"  method {m['method']['name']} ({m['method']['choice']}), star interval {m['method']['interval']}")
    compute = m.get("compute") or {}
    if compute.get("network"):
        from iimdepth.compute import describe

        w = compute.get("weights") or {}
        if w:
            from iimdepth.models.inference import describe_weights

            click.echo(f"  network {describe_weights(w)}")
        click.echo(f"  network on {describe(compute)}")
    d = m["depth"]
    click.echo(f"  depth {d.get('min', float('nan')):.4g} .. {d.get('max', float('nan')):.4g} {d['unit']}; "
               f"{m['point_cloud']['points']} points, {m['point_cloud']['dense_points']} dense")
    mm = m["metrics"]
    click.echo(f"  DE(depth) {mm['discrete_entropy_depth']:.3f} bits; PSD centre view {mm['psd_centre_view']:.3f}, "
               f"render {mm['psd_render_top']:.3f}")
    c = m.get("consistency") or {}
    if c.get("heldout_views_mae") is not None:
        n = c["views_held_out"]
        click.echo(f"  held-out views MAE {c['heldout_views_mae']:.5f} ({n} view{'s' * (n != 1)} the method did "
                   f"not read; no ground truth needed)")
    elif c.get("reason"):
        click.echo(f"  held-out views MAE: none ({c['reason']})")
    for w in m["input"].get("warnings", []) or []:
        click.echo(f"iimdepth: warning: {w}", err=True)
    click.echo(f"  {m['timings_s']['total']:.2f} s; report: {result.out_dir / 'report.html'}")
