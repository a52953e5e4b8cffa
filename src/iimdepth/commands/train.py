"""`iimdepth train --config configs/<name>.toml [--resume]`: train a registered network.

Multi-process data parallel: ``torchrun --nproc_per_node K -m iimdepth train --config ...`` (gloo on CPU,
NCCL on CUDA). ``--export PATH`` writes the run's best (or latest) weights as safetensors + JSON.
"""

from __future__ import annotations

import os
from pathlib import Path

import click

from iimdepth.commands import OutFolder, quiet_option


@click.command("train")
@click.option("--config", "config_path", required=True, type=click.Path(path_type=Path),
              help="TOML training config (see configs/).")
@click.option("--resume", is_flag=True, help="Continue the run in the config's [train] out from checkpoint.pt.")
@click.option("--max-steps", type=int, default=None, help="Stop after this many steps in this session (smoke runs).")
@click.option("--max-minutes", type=float, default=None,
              help="Stop (with a checkpoint) after this much wall time; overrides [train] max_minutes.")
@click.option("--out", "out_dir", type=OutFolder(path_type=Path), default=None,
              help="Run folder; overrides [train] out.")
@click.option("--export", "export_path", type=click.Path(path_type=Path), default=None,
              help="Do not train: write the run's weights to this .safetensors (+ .json) and exit.")
@click.option("--export-from", type=click.Choice(["best", "checkpoint"]), default="best", show_default=True,
              help="Which state --export writes.")
@click.option("--prepare", is_flag=True,
              help="Do not train: render the missing scenes and compute the [data] teacher's targets and the "
                   "sources' pseudo-labels (targets = '<method>') into the cache with every core, then exit "
                   "(under torchrun rank 0 would do it on one thread).")
@quiet_option
def command(config_path: Path, resume: bool, max_steps: int | None, max_minutes: float | None, out_dir: Path | None,
            export_path: Path | None, export_from: str, prepare: bool, quiet: bool) -> None:
    """Train the network of a TOML config (checkpoints, validation each epoch, log.csv, curves.png); a
    config with ``[model] name = "refiner"`` trains the refiner of ``refined-cv`` (`iimdepth.train.refiner`)."""
    from iimdepth.errors import InputError, naming
    from iimdepth.io.tomlfile import read_toml
    from iimdepth.train.config import load_config
    from iimdepth.train.refiner import is_refiner_config

    overrides = {}
    if max_minutes is not None:
        overrides["train.max_minutes"] = max_minutes
    if out_dir is not None:
        overrides["train.out"] = str(out_dir.resolve())
    raw = read_toml(config_path, what="config file")
    if is_refiner_config(raw):
        _refiner(raw, config_path, overrides, resume, max_steps, export_path, export_from, prepare, quiet)
        return
    if prepare:  # render in parallel processes (a setting that does not change the scenes)
        overrides["data.workers"] = max(2, os.cpu_count() or 1)
    cfg = load_config(config_path, overrides=overrides, raw=raw)
    if export_path is not None:
        from iimdepth.train.loop import export_weights

        _export(export_path, lambda: export_weights(cfg.train.out, export_path, which=export_from))
        return
    if prepare:
        import signal

        from iimdepth.train.data import load_scenes

        def _interrupt(*_):  # SIGTERM as Ctrl-C: the render pool is stopped, not left running
            raise KeyboardInterrupt

        old_term = signal.signal(signal.SIGTERM, _interrupt)
        try:
            scenes = load_scenes(cfg.data, progress=not quiet)
        except InputError as exc:
            raise naming(f"{cfg.path or 'config'} [data]", exc) from None
        finally:
            signal.signal(signal.SIGTERM, old_term)
        click.echo(f"{len(scenes)} scene(s) ready in {cfg.data.cache}"
                   + (f", with the targets of {Path(cfg.data.teacher).name}" if cfg.data.teacher else "")
                   + "".join(f", {len(s.paths)} with the pseudo-labels of {s.targets}" for s in cfg.data.sources
                             if s.targets))
        return
    _check_training(max_steps, cfg.train.out)
    from iimdepth.train.loop import train

    try:
        summary = train(cfg, resume=resume, progress=not quiet, max_steps=max_steps)
    except MemoryError as exc:  # the batch, not the input, is what the user can change here
        raise InputError(f"{cfg.path or 'config'}: out of memory while training ({exc or 'MemoryError'}); lower "
                         f"[train] batch_size (now {cfg.train.batch_size}) or [data] patch / context (now "
                         f"{cfg.data.patch} / {cfg.data.context})") from None
    if summary.get("world_size", 1) == 1 or int(os.environ.get("RANK", "0")) == 0:
        click.echo(
            f"stopped ({summary['reason']}) at epoch {summary['epoch']}, step {summary['global_step']}, "
            f"{summary['wall_s'] / 60:.1f} min of training; run folder {summary['out']}"
        )


def _export(export_path: Path, write) -> None:
    """``--export``: refuse a name that is not ``.safetensors`` or cannot be written, then `write()` it."""
    from iimdepth.errors import InputError
    from iimdepth.io.atomic import check_output_file

    if export_path.suffix != ".safetensors":
        raise InputError(f"--export {export_path}: the file name must end in .safetensors")
    check_output_file(export_path, what="--export file")
    p = write()
    click.echo(f"wrote {p} and {p.with_suffix('.json')}")


def _check_training(max_steps: int | None, out: str) -> None:
    """Before training: a valid ``--max-steps`` and a run folder that can be written."""
    from iimdepth.errors import InputError
    from iimdepth.io.atomic import check_output_dir

    if max_steps is not None and max_steps < 1:
        raise InputError(f"--max-steps must be >= 1, got {max_steps}")
    check_output_dir(out, what="run folder ([train] out / --out)")


def _refiner(raw: dict, config_path: Path, overrides: dict, resume: bool, max_steps: int | None,
             export_path: Path | None, export_from: str, prepare: bool, quiet: bool) -> None:
    """`command` for a refiner config (`raw`, the parsed TOML): the same options, one process."""
    from iimdepth.train import refiner
    from iimdepth.train.config import _base_dir

    cfg = refiner.refiner_config(raw, where=str(config_path), base=_base_dir(config_path), overrides=overrides)
    if export_path is not None:
        _export(export_path, lambda: refiner.export(cfg, export_path, which=export_from))
        return
    if prepare:
        paths = refiner.scene_paths(cfg.data.train + cfg.data.validation)
        refiner.prepare(paths, cfg.data.cache, cfg.data.method, refiner.model_offsets(cfg.model),
                        base=cfg.data.base, progress=not quiet)
        click.echo(f"{len(paths)} scene(s) ready in {cfg.data.cache}")
        return
    _check_training(max_steps, cfg.train.out)
    s = refiner.train(cfg, resume=resume, progress=not quiet, max_steps=max_steps)
    click.echo(f"stopped ({s['reason']}) at step {s['global_step']}, {s['wall_s'] / 60:.1f} min of training; "
               f"run folder {s['out']}")
