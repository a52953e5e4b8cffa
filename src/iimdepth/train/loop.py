"""The training loop: MAE with masks, Adam with the paper's step decay, bf16 autocast, checkpoints,
`--resume`, validation each epoch, a CSV log and a PNG of the curves, DDP under ``torchrun``.

Run state lives in ``[train] out`` (default ``runs/cnn3d2d``):

* ``checkpoint.pt``: the latest state (model, optimiser, epoch, step, wall time, log, config, the patch
  sampler's random state) -- written every ``checkpoint_minutes``, at the end of every epoch, on
  SIGTERM/Ctrl-C and when ``max_minutes`` is reached; ``--resume`` continues from it: a single-process
  run split into sessions gives the same weights as one uninterrupted run (other DDP ranks re-seed their
  patch streams from the step count). Settings that do not change the result (threads, memory layout,
  device, time budget, ...) may differ on resume, and a larger ``epochs`` extends a finished run;
* ``best.pt``: the state with the lowest validation MSE x100 so far;
* ``log.csv`` (one row per epoch) and ``curves.png``.

Learning rate: ``lr * lr_decay ** (epoch // lr_decay_every)``, times a linear warm-up over the first
``warmup_steps`` steps. ``batch_size`` is the global batch: under ``torchrun --nproc_per_node K`` each of
the K processes draws its own ``batch_size / K`` patches and DDP averages the gradients (gloo on CPU,
NCCL on CUDA); rank 0 validates, logs and checkpoints. On a busy shared CPU, K processes of one thread
each run several times faster than one process of K threads (no OpenMP barriers between time slices).
"""

from __future__ import annotations

import csv
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from iimdepth.errors import InputError, naming
from iimdepth.train.config import Config

LOG_FIELDS = ("epoch", "step", "patches", "train_mae", "lr", "wall_s", "patches_per_s", "val_mse_x100",
              "val_badpix_0.07", "val_badpix_0.03", "val_badpix_0.01", "val_s")


#: why a run stops early, in the order of precedence when ranks disagree (index 0: not stopping)
_STOP_REASONS = ("done", "max_steps", "max_minutes", "budget_minutes", "signal")


class _Stop(Exception):
    """Raised to end a session early; `reason` is one of `_STOP_REASONS`."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def lr_at(cfg: Config, epoch: int, step: int) -> float:
    t = cfg.train
    lr = t.lr * t.lr_decay ** (epoch // max(1, t.lr_decay_every))
    if t.warmup_steps > 0 and step < t.warmup_steps:
        lr *= (step + 1) / t.warmup_steps
    return lr


def masked_mae(pred, gt, mask):
    import torch

    m = mask.to(pred.dtype)
    return (torch.abs(pred.float() - gt) * m).sum() / m.sum().clamp_min(1.0)


def validate(model, scenes: list, cfg: Config, *, device, precision: str = "fp32") -> dict:
    """Metrics (mean over the validation scenes) of `model` on `scenes` [(name, LightField)].

    `precision` is the training steps' (`iimdepth.compute.training_precision`), never bf16 on a CPU
    without bf16 kernels."""
    from iimdepth.epi import star_tensor
    from iimdepth.models.inference import predict_star

    try:
        from iimdepth.metrics import error_metrics
    except ImportError:  # pragma: no cover - metrics is part of the package
        error_metrics = None
    rows = []
    n = model.n_views
    for _, lf in scenes:
        star = lf.star(n_views=n, interval=cfg.data.interval)
        d = predict_star(model, star_tensor(star), tile=cfg.validation.tile,
                         precision=precision, device=str(device))
        d = d / star.interval
        rows.append(error_metrics(d, lf.disparity, border=cfg.validation.border))
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def plot_curves(log_path: Path, png_path: Path, *, title: str = "") -> None:
    """PNG of the training MAE and the validation MSE x100 / BadPix(0.07) from ``log.csv``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from iimdepth.io.atomic import atomic_path

    rows = list(csv.DictReader(open(log_path, newline="")))
    if not rows:
        return
    ep = [int(r["epoch"]) for r in rows]
    hours = [float(r["wall_s"]) / 3600 for r in rows]
    fig, axs = plt.subplots(1, 3, figsize=(12, 3.4))
    axs[0].plot(ep, [float(r["train_mae"]) for r in rows], "o-", ms=3)
    axs[0].set(xlabel="epoch", ylabel="train MAE [px]", title="training loss")
    for ax, key, lab in ((axs[1], "val_mse_x100", "MSE x100"), (axs[2], "val_badpix_0.07", "BadPix(0.07) [%]")):
        vals = [float(r[key]) if r[key] not in ("", None) else np.nan for r in rows]
        ax.plot(ep, vals, "o-", ms=3, color="C1")
        ax.set(xlabel="epoch", ylabel=lab, title=f"validation {lab}")
        ax.grid(alpha=0.3)
    axs[0].grid(alpha=0.3)
    if hours:
        axs[0].text(0.98, 0.95, f"{hours[-1]:.2f} h", transform=axs[0].transAxes, ha="right", va="top", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def write_log(path: Path, rows: list[dict], fields: tuple[str, ...] = LOG_FIELDS) -> None:
    """``log.csv`` of a run (atomically): one row per epoch, the columns `fields` (blank where a row has none)."""
    from iimdepth.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            for r in rows:
                w.writerow({k: r.get(k, "") for k in fields})


def save_state(path: Path, state: dict) -> None:
    """A checkpoint (``torch.save``), written atomically."""
    import torch

    from iimdepth.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: str | os.PathLike, keys: tuple[str, ...] = ("model",)) -> dict:
    """The dict saved at `path`; `InputError` where it is missing, unreadable, or lacks one of `keys`."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no checkpoint to resume from")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise InputError(f"{path}: corrupt checkpoint ({type(exc).__name__}: {exc})") from None
    missing = [k for k in keys if k not in state] if isinstance(state, dict) else None
    if missing is None or missing:
        raise InputError(f"{path}: not a checkpoint of `iimdepth train` ("
                         + (f"a {type(state).__name__}" if missing is None else f"no {', '.join(missing)}") + ")")
    return state


#: What every checkpoint (`_Session.snapshot`) holds: resume and export read them.
_CHECKPOINT_KEYS = ("model", "optimizer", "epoch", "step_in_epoch", "global_step", "wall_s", "log", "config",
                    "model_name", "model_options", "config_path", "config_digest")


def initial_weights(path: str | os.PathLike, model, *, prune: bool = False) -> dict:
    """The state dict of ``[train] init``: a run's ``checkpoint.pt``/``best.pt`` or a ``.safetensors``
    export (with `prune`: of a wider cnn3d2d, cut to `model`'s widths); `InputError` when it is missing,
    unreadable or does not fit `model`."""
    from iimdepth.models.inference import check_state_fits, read_weights_state

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: [train] init weights not found")
    if path.suffix == ".safetensors":
        state = read_weights_state(path)
    else:
        state = load_checkpoint(path).get("model")
        if not isinstance(state, dict):
            raise InputError(f"{path}: not a training checkpoint (no model state)")
    if prune:
        from iimdepth.models.paper import pruned_state

        try:
            state = pruned_state(state, model)
        except InputError as exc:
            raise InputError(f"{path}: [train] init_prune: {exc}") from None
    check_state_fits(state, model, f"{path}: [train] init weights do not fit the configured model")
    return state


@dataclass
class _Progress:
    """Where a run stands: what a checkpoint saves and `--resume` restores."""

    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0
    wall_s: float = 0.0  # time in training steps, summed over sessions
    log: list = field(default_factory=list)  # the rows of log.csv
    best: float = math.inf  # lowest validation MSE x100 so far
    ep_loss_sum: float = 0.0
    ep_loss_n: int = 0

    @classmethod
    def from_checkpoint(cls, state: dict) -> "_Progress":
        return cls(epoch=state["epoch"], step_in_epoch=state["step_in_epoch"], global_step=state["global_step"],
                   wall_s=state["wall_s"], log=state["log"], best=state.get("best", math.inf),
                   ep_loss_sum=state.get("ep_loss_sum", 0.0), ep_loss_n=state.get("ep_loss_n", 0))


@dataclass
class _Session:
    """What one session of a run works with (fixed while it runs)."""

    cfg: Config
    model: object  # the network; `net` is it, or its DDP wrapper
    net: object
    opt: object
    sampler: object
    batches: object
    device: object
    precision: str  # "bf16" or "fp32" (`iimdepth.compute.training_precision`)
    autocast: object
    world: int
    is_main: bool
    out: Path
    steps_per_epoch: int
    val_scenes: list
    ema: object = None  # torch.optim.swa_utils.AveragedModel of `model` on rank 0 when [train] ema > 0
    t0: float = field(default_factory=time.time)  # session start, for max_minutes
    last_ckpt: float = field(default_factory=time.time)
    steps: int = 0  # optimiser steps in this session, for max_steps
    ep_t0: float = 0.0  # when this session began the current epoch, and its patches since
    ep_patches: int = 0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def checkpoint_path(self) -> Path:
        return self.out / "checkpoint.pt"

    def snapshot(self, p: _Progress) -> dict:
        d_cfg = self.cfg.data
        return {
            "model": self.model.state_dict(), "optimizer": self.opt.state_dict(), "epoch": p.epoch,
            "step_in_epoch": p.step_in_epoch, "global_step": p.global_step, "wall_s": p.wall_s, "log": p.log,
            "best": p.best, "ep_loss_sum": p.ep_loss_sum, "ep_loss_n": p.ep_loss_n, "config": self.cfg.to_dict(),
            "config_digest": self.cfg.digest(), "config_path": self.cfg.path, "model_name": self.cfg.model.name,
            "model_options": dict(self.model.options), "world_size": self.world,
            "sampler": None if d_cfg.workers else self.sampler.state(),  # worker streams are not resumed exactly
            "ema": None if self.ema is None else self.ema.state_dict(),
        }

    @property
    def evaluated(self):
        """The weights that are validated and exported: the moving average where there is one."""
        return self.model if self.ema is None else self.ema.module

    def save_checkpoint(self, p: _Progress) -> None:
        save_state(self.checkpoint_path, self.snapshot(p))
        self.last_ckpt = time.time()


def train(cfg: Config, *, resume: bool = False, progress: bool = True, max_steps: int | None = None) -> dict:
    """Train according to `cfg`; returns a summary dict (also for the model card).

    ``max_steps`` stops after that many optimiser steps in this session (tests, smoke runs).
    """
    import torch
    import torch.distributed as dist

    import iimdepth.epi  # noqa: F401  (imported now: a long run keeps the code it started with)
    import iimdepth.io.hci  # noqa: F401
    import iimdepth.metrics  # noqa: F401

    t_cfg = cfg.train
    world, rank, device = _start_processes(t_cfg)
    is_main = rank == 0
    out = Path(t_cfg.out)
    state = _checkpoint_to_resume(cfg, out / "checkpoint.pt") if resume else None
    if not resume and is_main and (out / "checkpoint.pt").exists():
        raise InputError(f"{out / 'checkpoint.pt'}: a run already exists there; pass --resume to continue it, "
                         "or change [train] out")
    if not resume and is_main:
        _check_run_folder(out)
    model, opt, prog = _model_and_optimiser(cfg, device, state)
    if getattr(model, "n_views", cfg.data.n_views) != cfg.data.n_views:  # said at the first step, without the keys
        raise InputError(f"{cfg.path or 'config'}: [data] n_views = {cfg.data.n_views}, but the {cfg.model.name} "
                         f"network reads {model.n_views} views per direction ([model] n_views): set both alike")
    sampler, batches, steps_per_epoch = _patch_stream(cfg, world, rank, device, prog, state, progress,
                                                      channels=getattr(model, "channels", None))
    val_scenes = _validation_scenes(cfg) if is_main else []
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    precision = _training_precision(t_cfg, device, is_main)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
    s = _Session(cfg=cfg, model=model, net=net, opt=opt, sampler=sampler, batches=batches, device=device,
                 precision=precision, autocast=autocast, world=world, is_main=is_main, out=out,
                 steps_per_epoch=steps_per_epoch, val_scenes=val_scenes,
                 ema=_moving_average(model, t_cfg.ema, state) if is_main else None)

    stop_flag = {"stop": False}

    def _on_term(signum, frame):  # finish the step, checkpoint, exit
        stop_flag["stop"] = True

    # Every rank: a SIGTERM to any worker sets its flag, the flags are all-reduced after the step, all
    # ranks stop together and rank 0 checkpoints (with the handler on rank 0 only, a SIGTERM to the other
    # workers killed them mid-step and rank 0 then died on the closed connection, losing the epoch).
    old_term = signal.signal(signal.SIGTERM, _on_term)
    reason = "done"
    try:
        if t_cfg.budget_minutes > 0 and prog.wall_s > 60 * t_cfg.budget_minutes:
            raise _Stop("budget_minutes")  # a resumed run whose budget is spent: nothing to do (all ranks agree)
        while prog.epoch < t_cfg.epochs:
            _train_epoch(s, prog, stop_flag, max_steps=max_steps, progress=progress)
            _end_epoch(s, prog, progress=progress)
            if s.distributed:
                dist.barrier()
    except _Stop as stop:
        reason = stop.reason
    except KeyboardInterrupt:
        if is_main:
            save_state(s.checkpoint_path, s.snapshot(prog))
        raise
    finally:
        signal.signal(signal.SIGTERM, old_term)
        batches.close()  # stops the data workers, if any
        if s.distributed and dist.is_initialized():
            dist.barrier()
            dist.destroy_process_group()
    return {"epoch": prog.epoch, "global_step": prog.global_step, "wall_s": prog.wall_s,
            "reason": reason if prog.epoch < t_cfg.epochs else "done", "best_val_mse_x100": prog.best,
            "steps_per_epoch": steps_per_epoch, "out": str(out), "world_size": world}


#: What a run writes into ``[train] out`` (the only entries a new run's folder may already hold).
RUN_FILES = ("checkpoint.pt", "best.pt", "log.csv", "curves.png")


def _check_run_folder(out: Path) -> None:
    """`InputError` for a new run's folder that holds anything but run files: ``out = "."`` wrote
    checkpoints among the user's configs and data."""
    if not out.is_dir():
        return
    others = sorted(p.name for p in out.iterdir() if p.name not in RUN_FILES and not p.name.startswith("."))
    if others:
        shown = ", ".join(others[:3]) + (" ..." if len(others) > 3 else "")
        raise InputError(f"{out}: [train] out holds other files ({shown}); name a new or empty folder for the run")


def _start_processes(t_cfg) -> tuple:
    """``(world, rank, device)`` from the ``torchrun`` environment; joins the process group (NCCL on
    CUDA, gloo on CPU) and sets the thread count."""
    import torch
    import torch.distributed as dist

    from iimdepth.compute import resolve_device

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(t_cfg.device)
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    if t_cfg.threads > 0:
        torch.set_num_threads(t_cfg.threads)
    return world, rank, device


def _checkpoint_to_resume(cfg: Config, ckpt_path: Path) -> dict:
    """The checkpoint at `ckpt_path`; `InputError` unless it was written with the same config (up to
    settings that do not change the result, and a larger ``epochs``)."""
    from iimdepth.train.config import strip_runtime

    state = load_checkpoint(ckpt_path, _CHECKPOINT_KEYS)
    theirs, ours = strip_runtime(state.get("config", {})), cfg.math_dict()
    # a setting added since the checkpoint was written (e.g. [train] ema) is what that run did at its default
    defaults = Config().math_dict()
    for sec, keys in ours.items():
        if isinstance(keys, dict) and isinstance(theirs.get(sec), dict):
            for k in set(keys) - set(theirs[sec]):
                if k in defaults.get(sec, {}):
                    theirs[sec][k] = defaults[sec][k]
    # more epochs extend a run: the schedule depends on the epoch only, so the history is unchanged
    theirs.get("train", {}).pop("epochs", None)
    ours.get("train", {}).pop("epochs", None)
    if cfg.train.epochs < state["epoch"]:
        raise InputError(f"{ckpt_path}: the run is at epoch {state['epoch']}, beyond [train] epochs = {cfg.train.epochs}")
    if theirs != ours:
        diff = sorted(f"{sec}.{k}" for sec in set(theirs) | set(ours)
                      for k in set(theirs.get(sec, {})) | set(ours.get(sec, {}))
                      if theirs.get(sec, {}).get(k) != ours.get(sec, {}).get(k))
        raise InputError(
            f"{ckpt_path}: was written with another config (differs in {', '.join(diff) or 'structure'}); "
            f"resume with the same config or start a new run in another [train] out"
        )
    return state


def _model_and_optimiser(cfg: Config, device, state: dict | None) -> tuple:
    """``(model, Adam, _Progress)``: seeded, from ``[train] init`` on a new run, from `state` on resume."""
    import torch

    from iimdepth.compute import to_channels_last
    from iimdepth.models import build_model

    t_cfg = cfg.train
    torch.manual_seed(t_cfg.seed)
    model = build_model(cfg.model.name, **cfg.model.options).to(device)
    if t_cfg.channels_last:
        to_channels_last(model)
    opt = torch.optim.Adam(model.parameters(), lr=t_cfg.lr)
    prog = _Progress()
    if state is None and t_cfg.init:
        model.load_state_dict(initial_weights(t_cfg.init, model, prune=t_cfg.init_prune))
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        prog = _Progress.from_checkpoint(state)
    return model, opt, prog


def _moving_average(model, decay: float, state: dict | None):
    """`torch.optim.swa_utils.AveragedModel` of `model` with decay `decay` per step (None for 0),
    continued from `state`'s average on resume; a new run's average starts at the initial weights."""
    if decay <= 0:
        return None
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)
    if state is not None and state.get("ema") is not None:
        ema.load_state_dict(state["ema"])
    else:
        ema.update_parameters(model)  # the first update copies: the average starts where training does
    return ema


def ema_weights(state: dict) -> dict | None:
    """The model weights of a checkpoint's moving average (`_moving_average`), or None without one."""
    ema = state.get("ema")
    if not ema:
        return None
    return {k[len("module."):]: v for k, v in ema.items() if k.startswith("module.")}


def _patch_stream(cfg: Config, world: int, rank: int, device, prog: _Progress, state: dict | None,
                  progress: bool, channels: int | None = None) -> tuple:
    """``(sampler, batches, steps_per_epoch)``: this rank's stream of training batches, continued where
    `state` left it."""
    import torch.distributed as dist

    from iimdepth.train.data import PatchSampler, batch_stream, load_scenes, stream_seed

    t_cfg, d_cfg = cfg.train, cfg.data
    is_main = rank == 0
    # Rank 0 renders and caches missing scenes first; the others then only read the cache (two ranks
    # writing one cache folder at once crashed a torchrun test run).
    if world > 1 and not is_main:
        dist.barrier()
    try:
        scenes = load_scenes(d_cfg, progress=progress and is_main)
    except InputError as exc:  # a missing scene folder, no sources: name the config it came from
        raise naming(f"{cfg.path or 'config'} [data]", exc) from None
    if world > 1 and is_main:
        dist.barrier()
    _check_channels(cfg, scenes, channels)
    seed = stream_seed(t_cfg.seed, rank, prog.global_step)
    sampler = PatchSampler(scenes, d_cfg, cfg.augment, seed=seed)
    if state is not None and is_main and state.get("sampler") is not None and not d_cfg.workers:
        sampler.set_state(state["sampler"])  # rank 0 continues its patch stream exactly
    if t_cfg.batch_size % world:
        raise InputError(f"[train] batch_size {t_cfg.batch_size} is the global batch; it must be divisible by the "
                         f"{world} processes")
    per_rank = t_cfg.batch_size // world
    batches = batch_stream(sampler, d_cfg, cfg.augment, per_rank, seed=seed, pin_memory=device.type == "cuda")
    per_epoch = d_cfg.patches_per_epoch or sampler.grid_patches
    return sampler, batches, max(1, math.ceil(per_epoch / t_cfg.batch_size))


def _check_channels(cfg: Config, scenes: list, want: int | None) -> None:
    """`InputError` naming ``[model] channels`` where the training scenes have another channel count than
    the network reads (`want`; it was "this network reads 1 channel(s), got 3" at the first step)."""
    if want is None:
        return
    for sc in scenes:
        if sc.views.shape[-1] != want:
            raise InputError(f"{cfg.path or 'config'}: [model] channels = {want}, but the training scene {sc.name} "
                             f"has {sc.views.shape[-1]} channel(s): set [model] channels to match the data")


def _validation_scenes(cfg: Config) -> list:
    """``[(path, LightField)]`` of ``[validation] scenes``; `InputError` for one without GT disparity."""
    if not cfg.validation.scenes:
        return []
    from iimdepth.io.hci import read_hci

    scenes = [(p, read_hci(p)) for p in cfg.validation.scenes]
    for p, lf in scenes:
        if lf.disparity is None:
            raise InputError(f"{p}: a validation scene needs GT disparity")
    return scenes


def _training_precision(t_cfg, device, is_main: bool) -> str:
    from tqdm import tqdm

    from iimdepth.compute import training_precision, why_not_bf16

    precision = training_precision(t_cfg.bf16, device)
    if t_cfg.bf16 and precision == "fp32" and is_main:  # said once per run, not per step
        tqdm.write(f"[train] bf16 = true, but {why_not_bf16(device)}: training and validation run in fp32")
    return precision


def _train_epoch(s: _Session, p: _Progress, stop_flag: dict, *, max_steps: int | None, progress: bool) -> None:
    """The steps left in the current epoch; a checkpoint every ``checkpoint_minutes``; `_Stop` when the
    run must stop early (then after a checkpoint)."""
    from tqdm import tqdm

    t_cfg = s.cfg.train
    bar = tqdm(total=s.steps_per_epoch, initial=p.step_in_epoch, desc=f"epoch {p.epoch + 1}/{t_cfg.epochs}",
               unit="step", disable=not (progress and s.is_main), dynamic_ncols=True)
    s.ep_t0, s.ep_patches = time.time(), 0
    while p.step_in_epoch < s.steps_per_epoch:
        t0 = time.time()
        lr = lr_at(s.cfg, p.epoch, p.global_step)
        lv = _train_step(s, lr)
        if not math.isfinite(lv):
            raise InputError(f"training diverged at step {p.global_step} (loss {lv}); lower [train] lr")
        p.ep_loss_sum += lv
        p.ep_loss_n += 1
        p.step_in_epoch += 1
        p.global_step += 1
        s.steps += 1
        s.ep_patches += t_cfg.batch_size
        dt = time.time() - t0
        p.wall_s += dt
        bar.set_postfix(loss=f"{lv:.4f}", avg=f"{p.ep_loss_sum / p.ep_loss_n:.4f}", lr=f"{lr:.2e}",
                        pps=f"{t_cfg.batch_size / dt:.1f}")
        bar.update(1)
        stop, reason = _stop_reason(s, p, stop_flag["stop"], max_steps)
        if s.is_main and (stop or time.time() - s.last_ckpt > 60 * t_cfg.checkpoint_minutes):
            s.save_checkpoint(p)
        if stop:
            raise _Stop(reason)
    bar.close()


def _train_step(s: _Session, lr: float) -> float:
    """One optimiser step on the next batch at learning rate `lr`; returns the loss."""
    import torch

    t_cfg, d_cfg = s.cfg.train, s.cfg.data
    for g in s.opt.param_groups:
        g["lr"] = lr
    x, y, m = (a.to(s.device, non_blocking=True) for a in next(s.batches))
    s.model.train()
    model_pad = getattr(s.model, "pad", 4)  # the paper's network pads 4 px
    with s.autocast:
        # Patches cut with exactly the network's own padding of real context skip the padding
        # (EPINET pads 11 px, EPI-ORM 35: without this they do 2.4x / 6.7x the work).
        pred = s.net(x, pre_padded=True) if d_cfg.context == model_pad else s.net(x)
    if d_cfg.context not in (0, model_pad):
        c = d_cfg.context
        pred = pred[:, c:-c, c:-c]
    loss = masked_mae(pred, y, m)
    s.opt.zero_grad(set_to_none=True)
    loss.backward()
    if t_cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(s.model.parameters(), t_cfg.grad_clip)
    s.opt.step()
    if s.ema is not None:
        s.ema.update_parameters(s.model)
    return float(loss.detach())


def _stop_reason(s: _Session, p: _Progress, signalled: bool, max_steps: int | None) -> tuple[bool, str]:
    """``(stop, reason)`` after a step: a signal, ``max_minutes``, ``budget_minutes`` or `max_steps`;
    under DDP every rank stops together and names the same reason (each rank times its own steps, so
    one may cross the budget a step before the others)."""
    t_cfg = s.cfg.train
    stop, reason = signalled, "done"
    if t_cfg.max_minutes > 0 and time.time() - s.t0 > 60 * t_cfg.max_minutes:
        stop, reason = True, "max_minutes"
    if t_cfg.budget_minutes > 0 and p.wall_s > 60 * t_cfg.budget_minutes:
        stop, reason = True, "budget_minutes"
    if max_steps is not None and s.steps >= max_steps:
        stop, reason = True, "max_steps"
    if signalled:
        reason = "signal"
    if s.distributed:
        import torch
        import torch.distributed as dist

        code = torch.tensor([float(_STOP_REASONS.index(reason)) if stop else 0.0])
        dist.all_reduce(code, op=dist.ReduceOp.MAX)
        stop = code.item() > 0
        if stop:
            reason = _STOP_REASONS[int(code.item())]
    return stop, reason


def _end_epoch(s: _Session, p: _Progress, *, progress: bool) -> None:
    """Close the epoch: its log row; on rank 0 validation (every ``[validation] every`` epochs and at the
    last), ``best.pt``, log.csv, curves.png and a checkpoint."""
    from tqdm import tqdm

    cfg, t_cfg = s.cfg, s.cfg.train
    row = {"epoch": p.epoch + 1, "step": p.global_step, "patches": p.global_step * t_cfg.batch_size,
           "train_mae": p.ep_loss_sum / max(1, p.ep_loss_n), "lr": lr_at(cfg, p.epoch, p.global_step),
           "wall_s": round(p.wall_s, 1), "patches_per_s": round(s.ep_patches / max(1e-9, time.time() - s.ep_t0), 2)}
    p.epoch += 1
    p.step_in_epoch, p.ep_loss_sum, p.ep_loss_n = 0, 0.0, 0
    if not s.is_main:
        return
    if s.val_scenes and (p.epoch % cfg.validation.every == 0 or p.epoch == t_cfg.epochs):
        tv = time.time()
        try:
            metrics = validate(s.evaluated, s.val_scenes, cfg, device=s.device, precision=s.precision)
        except Exception as exc:  # a validation failure must not kill a long run
            if isinstance(exc, InputError) and not math.isfinite(p.best):
                # the settings or scenes never validate (a star that does not fit, a bad border): every epoch
                # would fail the same way, so the run stops here rather than train without validation
                raise InputError(f"{cfg.path or 'config'} [validation]: the first validation failed: {exc}") from None
            tqdm.write(f"epoch {p.epoch}: validation failed ({type(exc).__name__}: {exc})")
            metrics = {"mse_x100": math.inf, "badpix_0.07": math.nan}
        row.update({f"val_{k}": round(v, 5) for k, v in metrics.items() if f"val_{k}" in LOG_FIELDS})
        row["val_s"] = round(time.time() - tv, 1)
        p.log.append(row)
        if metrics["mse_x100"] < p.best:
            p.best = metrics["mse_x100"]
            save_state(s.out / "best.pt", s.snapshot(p))
        if progress:
            tqdm.write(f"epoch {p.epoch}: train MAE {row['train_mae']:.4f}, val MSE x100 "
                       f"{metrics['mse_x100']:.3f}, BadPix(0.07) {metrics['badpix_0.07']:.2f} %")
    else:
        p.log.append(row)
    write_log(s.out / "log.csv", p.log)
    plot_curves(s.out / "log.csv", s.out / "curves.png", title=f"{cfg.model.name} ({Path(cfg.path).name})")
    s.save_checkpoint(p)


def export_weights(run_dir: str | os.PathLike, dest: str | os.PathLike, *, which: str = "best",
                   extra: dict | None = None) -> Path:
    """Write the weights of run `run_dir` (``best.pt`` or ``checkpoint.pt``) as a safetensors + JSON pair:
    the moving average of the weights where the run kept one (``[train] ema``), else the weights."""
    from iimdepth.models import build_model
    from iimdepth.models.inference import save_weights

    run_dir = Path(run_dir)
    if which not in ("best", "checkpoint"):
        raise InputError(f"which must be 'best' or 'checkpoint', got {which!r}")
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: no such run folder (the config's [train] out, or --out)")
    if not (run_dir / f"{which}.pt").is_file():
        hint = ("no validation has succeeded in this run (or it has none); --export-from checkpoint exports the "
                "last state" if which == "best" else "the run has not saved a checkpoint yet")
        raise InputError(f"{run_dir / f'{which}.pt'}: nothing to export: {hint}")
    st = load_checkpoint(run_dir / f"{which}.pt", _CHECKPOINT_KEYS)
    model = build_model(st["model_name"], **st["model_options"])
    averaged = ema_weights(st)
    model.load_state_dict(st["model"] if averaged is None else averaged)
    last = st["log"][-1] if st["log"] else {}
    meta = {
        "trained": {
            "config": st["config_path"], "config_digest": st["config_digest"], "epoch": st["epoch"],
            "global_step": st["global_step"], "wall_s": round(st["wall_s"], 1), "checkpoint": which,
            "world_size": st.get("world_size", 1), "last_log": last,
            **({} if averaged is None else {"ema": (st.get("config") or {}).get("train", {}).get("ema")}),
        }
    }
    teacher = (st.get("config") or {}).get("data", {}).get("teacher")
    if teacher:  # a distilled network names the network it reproduces
        meta["distilled_from"] = Path(teacher).name
    meta.update(extra or {})
    return save_weights(model, dest, meta=meta)
