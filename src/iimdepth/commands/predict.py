"""`iimdepth predict INPUT --out DIR`: disparity of a light-field folder with a trained network.

Writes ``disparity.pfm``, ``disparity.tif``, ``disparity.png`` (16-bit + JSON scale) and
``disparity_colour.png`` into DIR; with GT in the input (HCI folders), prints MSE x100 and BadPix.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import click

from iimdepth.commands import VIEW_PATTERN_HELP, OutFolder, quiet_option


@click.command("predict")
@click.argument("input_path", metavar="INPUT", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=OutFolder(path_type=Path), help="Output folder.")
@click.option("--weights", default="auto", show_default=True,
              help="auto, paper, slim or a .safetensors file. auto: the paper's network (the slim one on CPUs "
                   "that run it in fp32 once it is as accurate); slim: the distilled half-width network, 1/4 of "
                   "the work, less accurate so far (docs/model_card_cnn3d2d_slim.md).")
@click.option("--interval", type=int, default=None,
              help="Star view interval (default: the largest within the disparity the network was trained for, "
                   "else 1).")
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default="auto", show_default=True,
              help="Arithmetic of the network: auto = bf16 where the device runs it fast (iimdepth info says "
                   "whether this CPU does), else fp32.")
@click.option("--tile", type=int, default=512, show_default=True, help="Output tile side (bounds memory).")
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda.")
@click.option("--pattern", default=None, help=VIEW_PATTERN_HELP)
@click.option("--tta", is_flag=True, default=False,
              help="Average the 8 rotations/transposes of the light field (8x the time; its scores: "
                   "docs/model_card_cnn3d2d.md).")
@quiet_option
def command(input_path: Path, out_dir: Path, weights: str, interval: int | None, precision: str, tile: int,
            device: str, pattern: str | None, tta: bool, quiet: bool) -> None:
    """Predict the centre-view disparity of the light field INPUT (an HCI or view folder)."""
    from iimdepth.errors import InputError
    from iimdepth.io.atomic import Claim, check_result_dir

    if tile < 16:
        raise InputError(f"--tile must be >= 16, got {tile}")
    check_result_dir(out_dir, what="--out folder")
    with Claim(out_dir):  # a second process predicting into the same folder is refused, not replaced
        d, dt, used, method, lf, paths = _predict(input_path, out_dir, weights, interval, precision, tile, device,
                                                  pattern, tta, quiet)
    w = method.compute["weights"]
    from iimdepth.models.inference import barely_trained_note, describe_weights

    click.echo(f"{method.name} ({describe_weights(w, validation=False)}): disparity "
               f"{d.min():.3f} .. {d.max():.3f} px per view step in {dt:.2f} s ({method.precision}, star "
               f"interval {used}{', 8-fold TTA' if tta else ''}); wrote "
               + ", ".join(str(p) for p in paths.values()))
    note = barely_trained_note(w)
    if note:
        click.echo(f"iimdepth: warning: {note}", err=True)
    if lf.disparity is not None:
        from iimdepth.metrics import error_metrics

        m = error_metrics(d, lf.disparity)
        click.echo("vs GT (15 px border): " + ", ".join(f"{k} {v:.4f}" for k, v in m.items()))


def _predict(input_path, out_dir, weights, interval, precision, tile, device, pattern, tta, quiet=False):
    """The work of `command` once --out is claimed: (disparity, seconds, interval, method, light field, paths)."""
    from iimdepth.errors import InputError, naming
    from iimdepth.io.atomic import atomic_dir
    from iimdepth.io.disparity import finite_range, write_disparity_outputs
    from iimdepth.io.views import read_lightfield
    from iimdepth.models.inference import CNNMethod

    if pattern is None and Path(input_path).exists():
        from iimdepth.io.inputs import detect_input

        if detect_input(input_path) == "capture":
            what = ("one image, which iimdepth reads as a raw EIA capture" if Path(input_path).is_file()
                    else "a raw EIA capture")
            raise InputError(f"{input_path}: {what}, not light-field views (predict reads a folder of views); "
                             f"'iimdepth run' decodes and estimates a capture in one go ('iimdepth decode' writes "
                             f"its views for predict)")
    lf = read_lightfield(input_path, pattern=pattern)
    try:
        lf.check_texture()  # before the network is built
    except InputError as exc:
        raise naming(input_path, exc) from None
    # any registered network: the weights say which, and the output names it
    method = CNNMethod(name=None, weights=weights, precision=precision, tile=tile, device=device,
                       progress=not quiet, tta=tta)
    if lf.disparity is not None:  # a broken GT is refused before the network runs; a tiny scene's is not scored
        from iimdepth.metrics import unscored_ground_truth

        why = unscored_ground_truth(lf.disparity, source=str(input_path))
        if why is not None:
            click.echo(f"iimdepth: warning: {why}; the depth is made without scores", err=True)
            lf = dataclasses.replace(lf, disparity=None)
    from iimdepth.methods import method_interval

    t0 = time.perf_counter()
    try:
        used = method_interval(method, lf, interval)
        d = method.estimate(lf, interval=used)
    except InputError as exc:  # e.g. a view grid too small for the network's star: name the input
        text = str(exc)
        if " (--views " in text:  # run's hint: predict has no --views or --method; say where they are
            text = text[:text.index(" (--views ")] + ("; predict runs a network that reads that star, 'iimdepth run "
                                                      "--method cost-volume --views N' reads smaller grids")
        raise naming(input_path, InputError(text)) from None
    dt = time.perf_counter() - t0
    with atomic_dir(out_dir, overwrite=True, manifest=True) as tmp:  # the folder is the result, whole
        # the colour figure's scale: the 0.5-99.5 percentiles, as run's (README, "File formats")
        paths = {k: Path(out_dir) / p.name for k, p in write_disparity_outputs(
            d, tmp, value_range=finite_range(d, percentile=0.5)).items()}
    return d, dt, used, method, lf, paths
