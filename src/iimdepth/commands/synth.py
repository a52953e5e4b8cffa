"""`iimdepth synth OUT_DIR --scenes N --seed S [...] [--eia]`: synthetic scenes with exact GT.

Writes one HCI-format folder per scene (`iimdepth.io.hci.write_hci`) named ``<family>_<seed>`` holding
the views, ``parameters.cfg``, ``gt_disp_lowres.pfm``, ``gt_depth_lowres.pfm``, plus ``scene.json`` (the
scene description), ``mask_visible.png`` (centre pixels unoccluded in every view) and
``contact_sheet.png``. With ``--eia`` also ``<family>_<seed>_eia/``: the integral-imaging capture (EIA,
white and dark frames, ``capture.json`` with the true lens lattice, ``gt_disp_lowres.pfm``: the
scene's ground truth, one value per lens) from `iimdepth.iim.simulate`.

With ``--preset real-traits`` every scene becomes only a capture with the traits of real microscope
captures (`iimdepth.synth.captures`: pitch, usable views, view size, rotation, the lens image, vignetting,
a mismatched white frame, low light, the lens's blur, all drawn from the seed), written as
``<family>_<seed>_eia/`` with its ground truth (``gt_disp_lowres.pfm``: the decoded centre view's);
``iimdepth evaluate`` and ``iimdepth run`` score it.
"""

from __future__ import annotations

import click

from iimdepth.commands import quiet_option

_FAMILIES = ("benchmark", "specimen", "fluorescent", "mixed")
_PRESETS = ("real-traits",)
#: Options a preset draws per scene itself (giving one with --preset is refused).
_PRESET_DRAWS = ("size", "views", "disparity_range", "noise_sigma", "supersample", "bits", "eia_jitter")


def _forward_model():
    """(simulate_capture, write_capture), or an InputError saying the forward model is unavailable."""
    from iimdepth.errors import InputError

    try:
        from iimdepth.io.capture import write_capture
        from iimdepth.iim.simulate import simulate_capture
    except ImportError as exc:
        raise InputError(
            f"--eia needs the integral-imaging forward model (iimdepth.iim.simulate.simulate_capture and "
            f"iimdepth.io.capture.write_capture), which is unavailable in this installation ({exc})"
        ) from None
    return simulate_capture, write_capture


@click.command("synth")
@click.argument("out_dir", type=click.Path(path_type=str))  # checked by check_output_dir: one line
@click.option("--scenes", "n_scenes", type=int, default=1, show_default=True, help="Number of scenes.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the first scene (scene i: seed + i).")
@click.option("--size", type=int, default=512, show_default=True, help="View size in pixels (square).")
@click.option("--views", type=int, default=9, show_default=True, help="Views per side of the grid (odd).")
@click.option("--family", type=click.Choice(_FAMILIES), default="benchmark", show_default=True,
              help="benchmark: mixed HCI-like scenes; specimen: microscope-like opaque reliefs; fluorescent: "
                   "translucent emitters on a dark background; mixed: benchmark and specimen alternately.")
@click.option("--disparity-range", nargs=2, type=float, default=(-3.0, 3.0), show_default=True,
              metavar="MIN MAX", help="Disparity range of the scenes (px per view step).")
@click.option("--noise", "noise_sigma", type=float, default=None,
              help="Sensor noise std at full white (default: drawn per scene in 0.002-0.012; 0: none).")
@click.option("--supersample", type=int, default=2, show_default=True, help="Anti-aliasing samples per pixel side.")
@click.option("--bits", type=click.Choice(["8", "16"]), default="8", show_default=True, help="PNG depth of the views.")
@click.option("--eia", is_flag=True, help="Also simulate an integral-imaging capture of every scene.")
@click.option("--eia-jitter", is_flag=True,
              help="With --eia: non-integer lens pitch, a small lattice rotation and offset drawn per scene.")
@click.option("--preset", type=click.Choice(_PRESETS), default=None,
              help="real-traits: only simulated IIM captures with real capture traits drawn per scene "
                   "(pitch 15-28 px, 9-17 usable views, 70-130 px views, ...) and their ground truth; "
                   "--family fluorescent or specimen, default: alternate by seed.")
@click.option("--overwrite", is_flag=True, help="Replace existing scene folders.")
@quiet_option
@click.pass_context
def command(ctx, out_dir, n_scenes, seed, size, views, family, disparity_range, noise_sigma, supersample, bits, eia,
            eia_jitter, preset, overwrite, quiet):
    """Render synthetic light fields with exact ground truth into OUT_DIR (HCI folders)."""
    from dataclasses import replace
    from pathlib import Path

    import numpy as np
    from tqdm import tqdm

    from iimdepth.errors import InputError
    from iimdepth.io.atomic import check_output_dir, to_jsonable, write_json_atomic
    from iimdepth.io.hci import write_hci
    from iimdepth.io.images import write_image
    from iimdepth.synth import generate
    from iimdepth.synth.compose import add_sensor_noise, noise_level
    from iimdepth.synth.contact import contact_sheet

    if n_scenes < 1:
        raise InputError(f"--scenes must be at least 1, got {n_scenes}")
    if seed < 0:
        raise InputError(f"--seed must be non-negative, got {seed}")
    if preset is not None:
        from click.core import ParameterSource

        given = [f"--{k.replace('_', '-')}" for k in _PRESET_DRAWS
                 if ctx.get_parameter_source(k) == ParameterSource.COMMANDLINE]
        if given:
            raise InputError(f"--preset {preset} draws {', '.join(given)} per scene itself; leave them out")
        fam = family if ctx.get_parameter_source("family") == ParameterSource.COMMANDLINE else None
        return _write_preset_captures(out_dir, n_scenes, seed, fam, overwrite, quiet)
    if eia_jitter and not eia:
        raise InputError("--eia-jitter only applies with --eia")
    if views < 3:  # checked before any scene is written: one view is no light field (and no lens image)
        raise InputError(f"--views must be an odd number >= 3 (a light field needs a grid of views), got {views}")
    if noise_sigma is not None and not 0 <= noise_sigma <= 0.5:
        raise InputError(f"--noise must be in [0, 0.5], got {noise_sigma}")
    sim = _forward_model() if eia else None
    out = check_output_dir(out_dir, what="output folder")
    jobs = []
    for i in range(n_scenes):
        s = seed + i
        fam = family if family != "mixed" else ("benchmark", "specimen")[i % 2]
        name = f"{fam}_{s:06d}"
        targets = [out / name] + ([out / f"{name}_eia"] if eia else [])
        for t in targets:
            if t.exists() and not overwrite:
                raise InputError(f"{t}: already exists (pass --overwrite to replace it)")
        jobs.append((s, fam, name))

    bar = tqdm(jobs, desc="synth", unit="scene", disable=n_scenes == 1 or quiet)
    for s, fam, name in bar:
        # render noise-free once: the capture gets its own sensor model, the views the synthetic noise
        clean = generate(s, size=size, views=views, disparity_range=tuple(disparity_range), family=fam,
                         noise_sigma=0.0, supersample=supersample, progress=n_scenes == 1 and not quiet)
        sigma = noise_level(s, noise_sigma)
        meta = dict(clean.meta)
        meta["scene"] = dict(meta["scene"], noise_sigma=sigma)
        lf = type(clean)(views=add_sensor_noise(clean.views, sigma, s), disparity=clean.disparity,
                         depth=clean.depth, meta=meta)
        folder = write_hci(lf, out / name, overwrite=overwrite, bits=int(bits))
        desc = {"scene": meta["scene"], "params": meta["params"], "depth_unit": meta["depth_unit"]}
        write_json_atomic(folder / "scene.json", desc)
        write_image(folder / "mask_visible.png", meta["visible"].astype(np.uint8) * np.uint8(255))
        write_image(folder / "contact_sheet.png", contact_sheet(lf))
        click.echo(f"wrote {folder}  (disparity {np.nanmin(lf.disparity):+.2f}..{np.nanmax(lf.disparity):+.2f} px, "
                   f"{len(meta['scene']['surfaces'])} surfaces)")
        if sim is not None:
            simulate_capture, write_capture = sim
            opts = {}
            if eia_jitter:
                rng = np.random.default_rng([s, 0xE1A])
                n_v, n_u = clean.grid
                opts = {"pitch": (n_u + float(rng.uniform(0.1, 0.9)), n_v + float(rng.uniform(0.1, 0.9))),
                        "rotation_deg": float(rng.uniform(-0.6, 0.6)),
                        "offset": (float(rng.uniform(0, 1)), float(rng.uniform(0, 1)))}
            # the ground truth goes with the capture (one value per lens, as the decoded views have it), so
            # that `run` and `evaluate` score it and warn where it lies beyond the range searched on captures
            cap = replace(simulate_capture(clean, seed=s, **opts), disparity=clean.disparity)
            cap.meta["synth"] = to_jsonable({"scene": name, "params": meta["params"], "hci_folder": name})
            cfolder = write_capture(cap, out / f"{name}_eia", overwrite=overwrite)
            click.echo(f"wrote {cfolder}  (EIA {cap.shape[1]}x{cap.shape[0]} px)")


def _write_preset_captures(out_dir, n_scenes: int, seed: int, family: str | None, overwrite: bool,
                           quiet: bool = False) -> None:
    """``--preset real-traits``: scene ``seed + i`` as a capture with drawn real traits and its GT."""
    import numpy as np
    from tqdm import tqdm

    from iimdepth.errors import InputError
    from iimdepth.io.atomic import check_output_dir
    from iimdepth.synth.captures import CAPTURE_FAMILIES, draw_traits, simulate_real_capture

    if family is not None and family not in CAPTURE_FAMILIES:
        raise InputError(f"--preset real-traits shows {' or '.join(CAPTURE_FAMILIES)} scenes, not --family {family}")
    _, write_capture = _forward_model()
    out = check_output_dir(out_dir, what="output folder")
    jobs = []
    for s in range(seed, seed + n_scenes):
        traits = draw_traits(s, family)
        target = out / f"{traits.family}_{s:06d}_eia"
        if target.exists() and not overwrite:
            raise InputError(f"{target}: already exists (pass --overwrite to replace it)")
        jobs.append((traits, target))
    for traits, target in tqdm(jobs, desc="synth captures", unit="capture", disable=n_scenes == 1 or quiet):
        cap, _ = simulate_real_capture(traits, progress=n_scenes == 1 and not quiet)
        write_capture(cap, target, overwrite=overwrite)
        sim, gt = traits.simulate, cap.disparity
        click.echo(f"wrote {target}  (EIA {cap.shape[1]}x{cap.shape[0]} px, pitch {sim['pitch'][0]:.2f} px, "
                   f"{traits.usable_views} of {traits.views_per_lens} views usable, views {traits.size[1]}x"
                   f"{traits.size[0]} px, GT {np.nanmin(gt):+.2f}..{np.nanmax(gt):+.2f} px on "
                   f"{100 * np.isfinite(gt).mean():.0f} % of the pixels)")
