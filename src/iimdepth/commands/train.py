"""`iimdepth train --config configs/<name>.toml [--resume]`: train a registered network.

Multi-process data parallel: ``torchrun --nproc_per_node K -m iimdepth train --config ...`` (gloo on CPU,
NCCL on CUDA). ``--export PATH`` writes the run's best (or latest) weights as safetensors + JSON.
"""

from __future__ import annotations

from pathlib import Path

import click


@click.command("train")
@click.option("--config", "config_path", required=True, type=click.Path(path_type=Path),
              help="TOML training config (see configs/).")
@click.option("--resume", is_flag=True, help="Continue the run in the config's [train] out from checkpoint.pt.")
@click.option("--max-steps", type=int, default=None, help="Stop after this many steps in this session (smoke runs).")
@click.option("--max-minutes", type=float, default=None,
              help="Stop (with a checkpoint) after this much wall time; overrides [train] max_minutes.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=None,
              help="Run folder; overrides [train] out.")
@click.option("--export", "export_path", type=click.Path(path_type=Path), default=None,
              help="Do not train: write the run's weights to this .safetensors (+ .json) and exit.")
@click.option("--export-from", type=click.Choice(["best", "checkpoint"]), default="best", show_default=True,
              help="Which state --export writes.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
def command(config_path: Path, resume: bool, max_steps: int | None, max_minutes: float | None, out_dir: Path | None,
            export_path: Path | None, export_from: str, quiet: bool) -> None:
    """Train the network of a TOML config (checkpoints, validation each epoch, log.csv, curves.png)."""
    from iimdepth.errors import InputError
    from iimdepth.io.atomic import check_output_dir, check_output_file
    from iimdepth.train.config import load_config

    overrides = {}
    if max_minutes is not None:
        overrides["train.max_minutes"] = max_minutes
    if out_dir is not None:
        overrides["train.out"] = str(out_dir.resolve())
    cfg = load_config(config_path, overrides=overrides)
    if export_path is not None:
        from iimdepth.train.loop import export_weights

        if export_path.suffix != ".safetensors":
            raise InputError(f"--export {export_path}: the file name must end in .safetensors")
        check_output_file(export_path, what="--export file")
        p = export_weights(cfg.train.out, export_path, which=export_from)
        click.echo(f"wrote {p} and {p.with_suffix('.json')}")
        return
    if max_steps is not None and max_steps < 1:
        raise InputError(f"--max-steps must be >= 1, got {max_steps}")
    check_output_dir(cfg.train.out, what="run folder ([train] out / --out)")
    from iimdepth.train.loop import train

    summary = train(cfg, resume=resume, progress=not quiet, max_steps=max_steps)
    if summary.get("world_size", 1) == 1 or int(__import__("os").environ.get("RANK", "0")) == 0:
        click.echo(
            f"stopped ({summary['reason']}) at epoch {summary['epoch']}, step {summary['global_step']}, "
            f"{summary['wall_s'] / 60:.1f} min of training; run folder {summary['out']}"
        )
