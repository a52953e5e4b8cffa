"""`iimdepth evaluate SCENE... --methods m1,m2 [--wmf/--no-wmf] --out DIR`: metrics, tables, figures.

A SCENE may also be a raw integral-imaging capture (an EIA image or capture folder): it is decoded and
run through the stages of ``iimdepth run`` (`iimdepth.evaluate._CapturePath`) and scored on its ground
truth where it has one (simulated captures: ``iimdepth synth --preset real-traits``).
"""

from __future__ import annotations

import click

from iimdepth.commands import VIEW_PATTERN_HELP, OutFolder, quiet_option
from iimdepth.methods import available


def _parse_options(items: tuple[str, ...]) -> dict[str, dict]:
    """``METHOD.KEY=VALUE`` items to ``{method: {key: value}}`` (values as `parse_option_value` reads them,
    as ``run -o`` does)."""
    from iimdepth.commands import parse_option_value
    from iimdepth.errors import InputError

    out: dict[str, dict] = {}
    for item in items:
        left, eq, value = item.partition("=")
        method, dot, key = left.partition(".")
        if not (eq and dot and method and key):
            raise InputError(f"--option {item!r}: expected METHOD.KEY=VALUE, e.g. cost-volume.n_labels=41")
        parsed = parse_option_value(value)
        if isinstance(parsed, list):
            parsed = tuple(parsed)
        out.setdefault(method, {})[key] = parsed
    return out


@click.command("evaluate")
@click.argument("scenes", nargs=-1, required=True, type=click.Path(path_type=str))
@click.option("--methods", "methods", default="epi-st,cost-volume", show_default=True,
              help="Comma-separated method names: " + ", ".join(available()) + ".")
@click.option("--wmf/--no-wmf", default=True, show_default=True,
              help="Also score every map after the weighted median filter.")
@click.option("--wmf-radius", type=int, default=None,
              help="WMF window radius (px); default run's: the views' shorter side // 16, within 2..7.")
@click.option("--wmf-sigma", type=float, default=25.5, show_default=True, help="WMF guide sigma (8-bit levels).")
@click.option("--interval", type=int, default=None, help="Star interval (default: each method's choice).")
@click.option("--border", type=int, default=15, show_default=True, help="Pixels ignored on each side.")
@click.option("--option", "options", multiple=True, metavar="METHOD.KEY=VALUE",
              help="A method option, e.g. cost-volume.n_labels=41 (repeatable).")
@click.option("--out", "out_dir", required=True, type=OutFolder(path_type=str), help="Output folder.")
@click.option("--pattern", default=None, help=VIEW_PATTERN_HELP)
@click.option("--no-figures", is_flag=True, help="Skip the figure grids.")
@click.option("--dpi", type=click.IntRange(20, 300), default=80, show_default=True, help="Figure resolution.")
@quiet_option
def command(scenes, methods, wmf, wmf_radius, wmf_sigma, interval, border, options, out_dir, pattern, no_figures,
            dpi, quiet):
    """Score depth methods on scene folders (HCI format or view folders) and raw IIM captures.

    Per scene and method: MSE x100, RMSE, BadPix(0.07/0.03/0.01) where the scene has ground truth, the
    discrete entropy and PSD of the 8-bit disparity map, the held-out-view score (no GT needed) and the
    runtime; for methods that give a confidence, BadPix(0.07) of the 80 % most confident pixels and the
    sparsification curve. Writes results.md (with the rank correlation of the held-out score and the GT
    errors), results.csv, results.json, figure_<scene>.png and sparsification_<scene>.png into --out.
    """
    from iimdepth.errors import InputError
    from iimdepth.evaluate import GT_ROW, evaluate, markdown_table, write_results
    from iimdepth.io.atomic import check_result_dir
    from iimdepth.methods import available

    names = [m.strip() for m in methods.split(",") if m.strip()]
    if not names:
        raise InputError("--methods: give at least one method name")
    unknown = [m for m in names if m not in available()]
    if unknown:
        raise InputError(f"--methods: unknown {', '.join(unknown)}; available: {', '.join(available())}")
    opts = _parse_options(options)
    stray = sorted(set(opts) - set(names))
    if stray:
        raise InputError(f"--option given for method(s) not in --methods: {', '.join(stray)}")
    if wmf_radius is not None and wmf_radius < 1:
        raise InputError(f"--wmf-radius must be >= 1, got {wmf_radius}")
    check_result_dir(out_dir, what="--out folder")
    from iimdepth.io.atomic import Claim

    with Claim(out_dir):  # held over the whole evaluation: a second one into --out is refused up front
        ev = evaluate(
            scenes, names, wmf=wmf,
            wmf_options={"sigma": wmf_sigma, **({"radius": wmf_radius} if wmf_radius is not None else {})},
            method_options=opts, interval=interval, border=border, pattern=pattern, progress=not quiet,
            keep_going=True,  # one failing scene or method does not lose the others' rows
        )
        failures = ev.settings.get("failures") or []
        if not any(r.method != GT_ROW for r in ev.rows):  # no method finished: a user error, as before any work
            raise InputError(failures[0]["error"] if failures else "nothing was scored")
        written = write_results(ev, out_dir, figures=not no_figures, dpi=dpi)
    click.echo(markdown_table(ev.rows), nl=False)
    for key, path in written.items():
        click.echo(f"wrote {path}")
    for f in failures:
        click.echo(f"FAILED {f['error']}", err=True)
    if failures:
        click.echo(f"evaluate: {len(failures)} scene/method run(s) failed (listed in results.md and "
                   f"results.json); the others were scored", err=True)
        raise SystemExit(1)
