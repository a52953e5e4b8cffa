"""Training of the ``refined-cv`` refiner (`iimdepth.models.refiner`) on scenes with ground truth.

``iimdepth train --config configs/refiner_capture_fluo.toml`` dispatches here when ``[model] name =
"refiner"``. A scene is a raw capture (decoded by ``iimdepth run``'s own load stage, so the refiner sees
what `run` will give it: simulated captures carry their decoded centre view's GT) or an HCI folder with
GT. Per scene the cost volume, its residual volume and the refiner's input are computed once and cached
(`prepare`); training then draws random crops with random rotations and flips (every input channel is a
scalar field) and minimises the L1 error of ``base + offset`` on the pixels with GT. One process, the
machine's threads: the network is ~54 k multiply-adds per pixel.

Config sections (every key checked; paths relative to the repository root for ``configs/*.toml``):

* ``[model]``: ``name = "refiner"``, ``width``, ``dilations``, ``offsets``, ``gate`` (`iimdepth.models.refiner.RefinerNet`);
* ``[data]``: ``train`` and ``validation`` (lists of capture folders, HCI folders or folders holding
  them), ``cache``, ``base`` (the method whose estimates are refined, default ``cost-volume``),
  ``method`` (options of the ``StarCostVolume`` of the residual volume, and of the base where it is
  the cost volume; captures get run's IIM disparity range unless given);
* ``[train]``: ``steps``, ``batch_size``, ``crop``, ``lr`` (cosine decay to ``lr_min``), ``loss``
  (``l1`` or ``log``) and ``loss_scale``, ``seed``,
  ``validate_every``, ``checkpoint_minutes``, ``max_minutes``, ``out``, ``threads``.

The run folder holds ``checkpoint.pt`` (every ``checkpoint_minutes`` and at the end: ``--resume``
continues the same random stream), ``best.pt`` (lowest validation ``select``, default the MAE), ``log.csv``
and ``curves.png``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from iimdepth.errors import InputError

LOG_FIELDS = ("epoch", "step", "patches", "train_mae", "lr", "wall_s", "val_mae", "val_mse_x100",
              "val_badpix_0.07", "val_badpix_0.03", "base_val_mae", "base_val_mse_x100", "base_val_badpix_0.07")


@dataclass(frozen=True)
class RefinerModelConfig:
    name: str = "refiner"
    width: int = 32
    dilations: tuple = (1, 2, 4, 8, 1)
    offsets: tuple = ()  # () = iimdepth.models.refiner.OFFSETS
    gate: bool = False


@dataclass(frozen=True)
class RefinerDataConfig:
    train: tuple = ()
    validation: tuple = ()
    cache: str = "cache/refiner"
    base: str = "cost-volume"  # the registered method whose estimates the refiner learns to correct
    method: dict = field(default_factory=dict)


@dataclass(frozen=True)
class RefinerTrainConfig:
    steps: int = 3000
    batch_size: int = 16
    crop: int = 48
    lr: float = 1e-3
    lr_min: float = 2e-5
    weight_decay: float = 0.0
    # "l1": the mean absolute error; "log": log(1 + |e| / loss_scale), which weighs a pixel's last
    # hundredths of a pixel as much as a gross error's removal (BadPix counts pixels, not pixels' errors)
    loss: str = "l1"
    loss_scale: float = 0.05
    select: str = "val_mae"  # the validation figure whose lowest value picks best.pt (a LOG_FIELDS column)
    seed: int = 0
    validate_every: int = 250
    checkpoint_minutes: float = 3.0
    max_minutes: float = 0.0  # 0: no limit
    out: str = "runs/refiner"
    threads: int = 0  # 0: torch's default


@dataclass(frozen=True)
class RefinerConfig:
    model: RefinerModelConfig
    data: RefinerDataConfig
    train: RefinerTrainConfig
    path: str = ""

    def math_dict(self) -> dict:
        """The settings that define the result (a resume must match them)."""
        d = dataclasses.asdict(self)
        d.pop("path")
        for k in ("checkpoint_minutes", "max_minutes", "out", "threads"):
            d["train"].pop(k)
        d["data"].pop("cache")
        return json.loads(json.dumps(d))


def is_refiner_config(raw: dict) -> bool:
    """Whether a parsed TOML config trains the refiner (``[model] name = "refiner"``)."""
    return isinstance(raw.get("model"), dict) and raw["model"].get("name") == "refiner"


def refiner_config(raw: dict, *, where: str, base: Path, overrides: dict | None = None) -> RefinerConfig:
    """Build a `RefinerConfig` from a parsed TOML dict; `InputError` for unknown keys or bad values."""
    from iimdepth.train.config import _build

    raw = json.loads(json.dumps(raw))
    for dotted, value in (overrides or {}).items():
        sec, _, key = dotted.partition(".")
        raw.setdefault(sec, {})[key] = value
    unknown = sorted(set(raw) - {"model", "data", "train"})
    if unknown:
        raise InputError(f"{where}: unknown section(s) {', '.join(unknown)} for the refiner; allowed: model, data, train")
    model = _build(RefinerModelConfig, raw.get("model", {}), f"{where} [model]")
    data = _build(RefinerDataConfig, raw.get("data", {}), f"{where} [data]")
    train = _build(RefinerTrainConfig, raw.get("train", {}), f"{where} [train]")
    if not isinstance(data.method, dict):
        raise InputError(f"{where} [data]: method must be a table of cost-volume options")
    res = lambda p: str((base / Path(os.path.expanduser(p))).resolve()) if not Path(p).is_absolute() else p
    data = dataclasses.replace(data, train=tuple(res(p) for p in data.train),
                               validation=tuple(res(p) for p in data.validation), cache=res(data.cache))
    train = dataclasses.replace(train, out=res(train.out))
    if not data.train:
        raise InputError(f"{where} [data]: train lists no scenes")
    from iimdepth.methods import available

    if data.base not in available():
        raise InputError(f"{where} [data]: base {data.base!r} is not a method; available: {', '.join(available())}")
    for name, v, lo in (("steps", train.steps, 1), ("batch_size", train.batch_size, 1), ("crop", train.crop, 16),
                        ("validate_every", train.validate_every, 1)):
        if v < lo:
            raise InputError(f"{where} [train]: {name} must be >= {lo}, got {v}")
    if train.select not in ("val_mae", "val_mse_x100", "val_badpix_0.07", "val_badpix_0.03"):
        raise InputError(f"{where} [train]: select must be val_mae, val_mse_x100, val_badpix_0.07 or "
                         f"val_badpix_0.03, got {train.select!r}")
    if train.loss not in ("l1", "log") or not train.loss_scale > 0:
        raise InputError(f"{where} [train]: loss must be 'l1' or 'log' with loss_scale > 0, got "
                         f"{train.loss!r}, {train.loss_scale!r}")
    if not train.lr > 0 or not 0 <= train.lr_min <= train.lr:
        raise InputError(f"{where} [train]: need lr > 0 and 0 <= lr_min <= lr, got {train.lr}, {train.lr_min}")
    build_net(model)  # bad model options -> InputError now
    return RefinerConfig(model=model, data=data, train=train, path=where)


def build_net(m: RefinerModelConfig):
    from iimdepth.models.refiner import build_refiner

    return build_refiner(offsets=model_offsets(m), width=m.width, dilations=tuple(m.dilations), gate=m.gate)


# -- data -------------------------------------------------------------------------------------------
def scene_paths(entries) -> list[Path]:
    """The scenes named by config entries: a capture or HCI folder itself, or a folder of them."""
    from iimdepth.evaluate import is_capture

    out: list[Path] = []
    for e in entries:
        p = Path(e)
        if not p.exists():
            raise InputError(f"{p}: no such scene folder (make simulated captures with `iimdepth synth "
                             f"OUT --preset real-traits --scenes N --seed S`)")
        if is_capture(p) or (p / "parameters.cfg").is_file():
            out.append(p)
            continue
        kids = sorted(q for q in p.iterdir() if q.is_dir() and (is_capture(q) or (q / "parameters.cfg").is_file()))
        if not kids:
            raise InputError(f"{p}: holds no capture or HCI scene folder")
        out.extend(kids)
    return out


def model_offsets(m: RefinerModelConfig) -> tuple[float, ...]:
    """The residual offsets of the model config (default `iimdepth.models.refiner.OFFSETS`)."""
    from iimdepth.models.refiner import OFFSETS

    return tuple(float(v) for v in m.offsets) or OFFSETS


def scene_features(path: Path, method_options: dict, offsets, base: str = "cost-volume", *,
                   built: dict | None = None) -> dict[str, np.ndarray]:
    """``{"features", "base", "gt"}`` of one scene, computed as ``iimdepth run`` would (load stage, the
    star interval it picks, the capture defaults of the cost volume). `built` keeps the base method
    between calls (a network is loaded once)."""
    from iimdepth.evaluate import is_capture
    from iimdepth.models.refiner import base_and_features
    from iimdepth.pipeline import RunSettings, choose_method, load_input

    settings = RunSettings(progress=False)
    lf = load_input(path, settings).lightfield
    if lf.disparity is None:
        raise InputError(f"{path}: no ground truth to train the refiner on")
    kind = "capture" if is_capture(path) else None
    cv = choose_method("cost-volume", method_options, kind=kind)[0]  # run's rule: captures get the IIM range
    interval = lf.star_interval(cv.n_views, None)
    base_method = None
    if base != "cost-volume":
        built = {} if built is None else built
        if kind not in built:
            built[kind] = choose_method(base, kind=kind)[0]
        base_method = built[kind]
    d0, feats = base_and_features(cv, lf, offsets, interval=interval, base_method=base_method)
    return {"features": feats.astype(np.float16), "base": d0, "gt": lf.disparity.astype(np.float32)}


def _cache_key(path: Path, method_options: dict, offsets, base: str) -> str:
    key = [str(path.resolve()), method_options, list(offsets)] + ([base] if base != "cost-volume" else [])
    h = hashlib.sha256(json.dumps(key, sort_keys=True).encode())
    return f"{path.name}-{h.hexdigest()[:10]}"


def prepare(paths: list[Path], cache: str | os.PathLike, method_options: dict, offsets, *, base: str = "cost-volume",
            progress: bool = True) -> list[dict[str, np.ndarray]]:
    """The cached `scene_features` of every path (computed where missing)."""
    from tqdm.auto import tqdm

    from iimdepth.io.atomic import atomic_path

    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    out, built = [], {}
    for p in tqdm(paths, desc="refiner data", unit="scene", disable=not progress):
        f = cache / f"{_cache_key(p, method_options, offsets, base)}.npz"
        if not f.is_file():
            item = scene_features(p, method_options, offsets, base, built=built)
            with atomic_path(f) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, **item)
        with np.load(f) as z:
            out.append({k: z[k] for k in z.files} | {"name": p.name})
    return out


class CropSampler:
    """Random crops of the cached scenes (weighted by their GT pixels), rotated/flipped at random."""

    def __init__(self, scenes: list[dict], crop: int, rng: np.random.Generator) -> None:
        known = [int(np.isfinite(s["gt"]).sum()) for s in scenes]
        self.scenes = [s for s, n in zip(scenes, known) if n > 0]
        if not self.scenes:
            raise InputError("refiner training: no scene has ground-truth pixels")
        w = np.array([n for n in known if n > 0], np.float64)
        self.p = w / w.sum()
        self.crop = crop
        self.rng = rng

    def batch(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(features (n, F, c, c), base (n, c, c), gt (n, c, c))`` float32 (gt NaN where unknown)."""
        xs, bs, gs = [], [], []
        for _ in range(n):
            s = self.scenes[self.rng.choice(len(self.scenes), p=self.p)]
            h, w = s["gt"].shape
            c = min(self.crop, h, w)
            y0, x0 = self.rng.integers(0, h - c + 1), self.rng.integers(0, w - c + 1)
            f = s["features"][:, y0:y0 + c, x0:x0 + c].astype(np.float32)
            b = s["base"][y0:y0 + c, x0:x0 + c]
            g = s["gt"][y0:y0 + c, x0:x0 + c]
            k, flip = int(self.rng.integers(4)), bool(self.rng.integers(2))
            f, b, g = (np.rot90(a, k, axes=(-2, -1)) for a in (f, b, g))
            if flip:
                f, b, g = (a[..., ::-1] for a in (f, b, g))
            if c < self.crop:  # a small scene: pad to the batch's size, the padding has no GT
                pad = ((0, self.crop - c), (0, self.crop - c))
                f = np.pad(f, ((0, 0), *pad), mode="edge")
                b = np.pad(b, pad, mode="edge")
                g = np.pad(g, pad, constant_values=np.nan)
            xs.append(np.ascontiguousarray(f))
            bs.append(np.ascontiguousarray(b))
            gs.append(np.ascontiguousarray(g))
        return np.stack(xs), np.stack(bs), np.stack(gs)


# -- training ---------------------------------------------------------------------------------------
def lr_at(t: RefinerTrainConfig, step: int) -> float:
    """Cosine decay from ``lr`` to ``lr_min`` over ``steps``."""
    return t.lr_min + 0.5 * (t.lr - t.lr_min) * (1 + math.cos(math.pi * min(step, t.steps) / t.steps))


def validate(net, scenes: list[dict]) -> dict[str, float]:
    """Mean over `scenes` of the refined and the base map's MAE, MSE x100 and BadPix (15 px border,
    the HCI rule; the whole map where a scene is too small for it)."""
    from iimdepth.metrics import badpix, mse_x100
    from iimdepth.models.refiner import run_refiner

    rows = []
    for s in scenes:
        off, _ = run_refiner(net, s["features"].astype(np.float32))
        d, gt, base = s["base"] + off, s["gt"], s["base"]
        border = 15 if min(gt.shape) > 60 else 0
        m = np.isfinite(gt)
        inner = np.zeros_like(m)
        inner[border:gt.shape[0] - border, border:gt.shape[1] - border] = True
        sel = m & inner
        rows.append({"val_mae": float(np.abs(d - gt)[sel].mean()),
                     "val_mse_x100": mse_x100(d, gt, border=border, mask=m),
                     "val_badpix_0.07": badpix(d, gt, 0.07, border=border, mask=m),
                     "val_badpix_0.03": badpix(d, gt, 0.03, border=border, mask=m),
                     "base_val_mae": float(np.abs(base - gt)[sel].mean()),
                     "base_val_mse_x100": mse_x100(base, gt, border=border, mask=m),
                     "base_val_badpix_0.07": badpix(base, gt, 0.07, border=border, mask=m)})
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def train(cfg: RefinerConfig, *, resume: bool = False, progress: bool = True, max_steps: int | None = None
          ) -> dict[str, Any]:
    """Train (or continue with `resume`) the refiner of `cfg`; returns a summary (reason, step, out)."""
    import torch
    from tqdm.auto import tqdm

    from iimdepth.train.loop import load_checkpoint, plot_curves, save_state, write_log

    t = cfg.train
    if t.threads > 0:
        torch.set_num_threads(t.threads)
    out = Path(t.out)
    out.mkdir(parents=True, exist_ok=True)
    offs = model_offsets(cfg.model)
    train_scenes = prepare(scene_paths(cfg.data.train), cfg.data.cache, cfg.data.method, offs, base=cfg.data.base,
                           progress=progress)
    val_scenes = prepare(scene_paths(cfg.data.validation), cfg.data.cache, cfg.data.method, offs, base=cfg.data.base,
                         progress=progress) if cfg.data.validation else []
    torch.manual_seed(t.seed)
    net = build_net(cfg.model)
    opt = torch.optim.AdamW(net.parameters(), lr=t.lr, weight_decay=t.weight_decay)
    rng = np.random.default_rng(t.seed)
    step, rows, best, wall0 = 0, [], math.inf, 0.0
    ckpt = out / "checkpoint.pt"
    if resume:
        st = load_checkpoint(ckpt, ("model", "optimizer", "rng", "torch_rng", "step", "log", "best", "wall_s", "config"))
        if st.get("config") != cfg.math_dict():
            raise InputError(f"{ckpt}: was written by another refiner config; resume it with that one")
        net.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        step, rows, best, wall0 = st["step"], st["log"], st["best"], st["wall_s"]
    elif ckpt.exists():
        raise InputError(f"{ckpt}: a run is already there; pass --resume to continue it or choose another out")
    sampler = CropSampler(train_scenes, t.crop, rng)
    stop = {"signal": False}
    old = signal.signal(signal.SIGTERM, lambda *_: stop.update(signal=True))
    t0, last_ckpt = time.perf_counter(), time.perf_counter()
    start_step = step
    acc, n_acc = 0.0, 0
    reason = "done"

    def state() -> dict:
        return {"model": net.state_dict(), "optimizer": opt.state_dict(), "rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(), "step": step, "log": rows, "best": best,
                "wall_s": wall0 + time.perf_counter() - t0, "config": cfg.math_dict()}

    bar = tqdm(total=t.steps, initial=step, desc="refiner", unit="step", disable=not progress)
    try:
        net.train()
        while step < t.steps:
            x, b, g = sampler.batch(t.batch_size)
            target = torch.from_numpy(g - b)
            mask = torch.isfinite(target)
            lr = lr_at(t, step)
            for grp in opt.param_groups:
                grp["lr"] = lr
            off, _ = net(torch.from_numpy(x))
            err = (off - torch.nan_to_num(target))[mask].abs()
            loss = err.mean() if t.loss == "l1" else torch.log1p(err / t.loss_scale).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            acc, n_acc = acc + err.mean().item(), n_acc + 1  # the log: MAE whatever the loss
            bar.update(1)
            if step % t.validate_every == 0 or step == t.steps:
                net.eval()
                row = {"epoch": step // t.validate_every, "step": step, "patches": step * t.batch_size,
                       "train_mae": acc / max(1, n_acc), "lr": lr, "wall_s": round(wall0 + time.perf_counter() - t0, 1)}
                acc, n_acc = 0.0, 0
                if val_scenes:
                    row.update({k: round(v, 5) for k, v in validate(net, val_scenes).items()})
                    if row[t.select] < best:
                        best = row[t.select]
                        save_state(out / "best.pt", {"model": net.state_dict(), "step": step, "val": row})
                rows.append(row)
                write_log(out / "log.csv", rows, LOG_FIELDS)
                plot_curves(out / "log.csv", out / "curves.png", title=f"refiner, {Path(cfg.path).name}")
                bar.set_postfix_str(f"val MAE {row.get('val_mae', float('nan')):.4f}")
                net.train()
            now = time.perf_counter()
            if now - last_ckpt > 60 * t.checkpoint_minutes:
                save_state(ckpt, state())
                last_ckpt = now
            if stop["signal"]:
                reason = "signal"
                break
            if max_steps is not None and step - start_step >= max_steps:
                reason = "max_steps"
                break
            if t.max_minutes > 0 and now - t0 > 60 * t.max_minutes:
                reason = "max_minutes"
                break
    finally:
        bar.close()
        signal.signal(signal.SIGTERM, old)
        save_state(ckpt, state())
    if not (out / "best.pt").exists():  # no validation scenes: the last state is the result
        save_state(out / "best.pt", {"model": net.state_dict(), "step": step, "val": rows[-1] if rows else {}})
    return {"reason": reason, "global_step": step, "epoch": step // t.validate_every,
            "wall_s": wall0 + time.perf_counter() - t0, "out": str(out), "world_size": 1}


def export(cfg: RefinerConfig, dest: str | os.PathLike, *, which: str = "best") -> Path:
    """Write the run's best (or latest) refiner as ``dest`` (.safetensors + .json with what it saw)."""
    from iimdepth.models.inference import save_weights
    from iimdepth.train.loop import load_checkpoint

    out = Path(cfg.train.out)
    st = load_checkpoint(out / ("best.pt" if which == "best" else "checkpoint.pt"), ("model", "step"))
    net = build_net(cfg.model)
    net.load_state_dict(st["model"])
    val = st.get("val") or (st.get("log") or [{}])[-1]
    meta = {"training": {"config": Path(cfg.path).name, "step": st["step"],
                         "train_scenes": [p.name for p in scene_paths(cfg.data.train)],
                         "validation_scenes": [p.name for p in scene_paths(cfg.data.validation)] if cfg.data.validation else [],
                         "base": cfg.data.base, "base_method_options": cfg.data.method, "validation": val}}
    return save_weights(net, dest, meta=meta, dtype="float32")
