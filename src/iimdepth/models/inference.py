"""Inference for the registered networks: weights I/O, tiled overlapping prediction, a `DepthMethod`.

* `predict_star` runs a network on a star tensor ``(4, N, C, H, W)`` of any size. Large inputs are cut
  into tiles of ``tile`` x ``tile`` output pixels, each run with ``model.margin`` pixels of real context
  on every side (clipped at the image edge, where the network pads as it does for a whole image); the
  centre of each tile is kept. The cuboid means used for the zero-mean normalisation are those of the
  whole image, so the result equals a whole-image pass up to float rounding, with peak memory bounded by
  the tile size (docs/performance.md, "Memory").
* Precision (`iimdepth.compute`): ``"auto"`` uses bf16 where it is the faster precision (CPUs with AMX or
  AVX512-BF16, CUDA GPUs with bf16) and fp32 elsewhere; ``"fp32"`` is the reference path.
* Weights: ``<name>.safetensors`` (tensors, stored as bfloat16 to keep the file small; loaded as float32)
  and ``<name>.json`` (model name, constructor options, training summary). The shipped weights are in
  ``iimdepth/models/weights/``.
* `CNNMethod` wraps a network as a `iimdepth.methods.DepthMethod` (``get_method("cnn3d2d")``), loading
  the shipped weights by default.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from iimdepth.compute import autocast, resolve_device, resolve_precision, to_channels_last
from iimdepth.errors import InputError, naming
from iimdepth.lightfield import N_DIHEDRAL, LightField, dihedral, dihedral_inverse_map

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
#: The paper's network at its widths (the reference: docs/model_card_cnn3d2d.md).
PAPER_WEIGHTS = WEIGHTS_DIR / "cnn3d2d.safetensors"
#: The same architecture at half the feature maps, distilled from it: 1/4 of the arithmetic, for CPUs
#: without fast bf16 (docs/model_card_cnn3d2d_slim.md).
SLIM_WEIGHTS = WEIGHTS_DIR / "cnn3d2d_slim.safetensors"
DEFAULT_WEIGHTS = PAPER_WEIGHTS
#: Names that ``--weights`` / ``weights=`` accept besides a file path.
NAMED_WEIGHTS = {"paper": PAPER_WEIGHTS, "slim": SLIM_WEIGHTS}
#: Whether ``"auto"`` takes the slim network where networks run in fp32 on a CPU. Off while the slim
#: network is outside issue 17's tolerance of the paper's on antinous (MSE x100 + 0.1, BadPix(0.07)
#: + 1 point); where it stands: docs/model_card_cnn3d2d_slim.md.
SLIM_FOR_FP32_CPUS = False
#: Inner tile of the fast CPU path: 128 px was the fastest of 96-256 (docs/performance.md).
FAST_CPU_TILE = 128


# -- weights ----------------------------------------------------------------------------------------
def save_weights(model, path: str | os.PathLike, *, meta: dict | None = None, dtype: str = "bfloat16") -> Path:
    """Write ``path`` (.safetensors) and its ``.json`` metadata atomically.

    ``dtype``: ``"bfloat16"`` (default: half the size, and the bf16 paths then compute with exactly the
    weights of the fp32 reference path; docs/performance.md), ``"float16"`` or ``"float32"``.
    """
    import torch
    from safetensors.torch import save_file

    from iimdepth.io.atomic import atomic_path, write_text_atomic

    dtypes = {"bfloat16": torch.bfloat16, "float16": torch.float16, "float32": torch.float32}
    if dtype not in dtypes:
        raise InputError(f"dtype must be one of {sorted(dtypes)}, got {dtype!r}")
    path = Path(path)
    tdt = dtypes[dtype]
    tensors = {k: v.detach().to("cpu", tdt).contiguous() for k, v in model.state_dict().items()}
    info = {"model": model.registry_name, "options": dict(model.options), "dtype": dtype}
    info.update(meta or {})
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"model": info["model"], "options": json.dumps(info["options"])})
    write_text_atomic(path.with_suffix(".json"), json.dumps(info, indent=2, sort_keys=True) + "\n")
    return path


#: Weights whose last recorded validation BadPix(0.07) is at least this (%) are barely trained: worse than
#: the best constant map on antinous, the shipped networks' validation scene (docs/decisions.md). `run` and
#: `predict` warn.
BARELY_TRAINED_BADPIX = 95.0


def recorded_validation(info: dict) -> dict | None:
    """``{"mse_x100", "badpix_0.07", "step", "of_steps"}``: the last validation the weights' training logged
    (``trained.last_log`` of their JSON) and at which step of the saved state's (they differ where training
    stopped between validations: the shipped EPINET, step 1600 of 1667); None where none is recorded
    (weights trained elsewhere, the refiner's own record)."""
    trained = (info or {}).get("trained") or {}
    log = trained.get("last_log") or {}
    scores = {k: log.get(f"val_{k}") for k in ("mse_x100", "badpix_0.07")}
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in scores.values()):
        return None
    return {**{k: float(v) for k, v in scores.items()}, "step": log.get("step"), "of_steps": trained.get("global_step")}


def describe_validation(val: dict) -> str:
    """``MSE x100 15.94, BadPix(0.07) 60.5 % in its last validation (step 6500, the saved state)``."""
    step, of = val.get("step"), val.get("of_steps")
    when = ("" if step is None else f" (step {step}, the saved state)" if step == of or of is None
            else f" (step {step}; saved at step {of})")
    return f"MSE x100 {val['mse_x100']:.2f}, BadPix(0.07) {val['badpix_0.07']:.1f} % in its last validation{when}"


def describe_weights(weights: dict, *, validation: bool = True) -> str:
    """One line for a network's weights (`CNNMethod.compute`'s ``weights``), the same in `run`, `predict`,
    the report and `evaluate`'s results.md: ``cnn3d2d.safetensors (width 1; --weights paper); MSE x100
    15.94, BadPix(0.07) 60.5 % in its last validation (...)``; the validation where recorded and asked for."""
    width = weights.get("width")
    inner = "; ".join(p for p in (f"width {width:g}" if isinstance(width, (int, float)) else "",
                                   weights.get("choice") or "") if p)
    line = f"{weights.get('file') or 'the network'}{f' ({inner})' if inner else ''}"
    val = weights.get("validation") if validation else None
    return f"{line}; {describe_validation(val)}" if val else line


def barely_trained_note(weights: dict) -> str | None:
    """A warning for weights (`CNNMethod.compute`'s ``weights``) whose recorded validation BadPix(0.07) is at
    least `BARELY_TRAINED_BADPIX`: their maps are no measurement. None otherwise."""
    val = (weights or {}).get("validation")
    if not val or val["badpix_0.07"] < BARELY_TRAINED_BADPIX:
        return None
    return (f"{weights.get('file', 'the network')} is barely trained: {describe_validation(val)} (the best "
            f"constant map scores BadPix(0.07) 86.6 % on antinous, where the shipped networks are validated); its "
            f"depth is not a measurement (model card in docs/)")


def read_weights_info(path: str | os.PathLike) -> dict:
    """The JSON metadata beside a weights file (or the file's own safetensors header)."""
    path = Path(path)
    js = path.with_suffix(".json")
    if js.is_file():
        try:
            info = json.loads(js.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{js}: corrupt weights metadata ({exc})") from None
        if not isinstance(info, dict) or "model" not in info:
            raise InputError(f"{js}: weights metadata must be a JSON object with a 'model' key")
        return _checked_info(info, js)
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as exc:
        raise InputError(f"{path}: not a readable safetensors file ({type(exc).__name__}: {exc})") from None
    if "model" not in meta:
        raise InputError(f"{path}: no {js.name} beside it and no model name in the file's metadata")
    try:
        options = json.loads(meta.get("options", "{}"))
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: corrupt 'options' in the file's metadata ({exc})") from None
    return _checked_info({"model": meta["model"], "options": options}, path)


def _checked_info(info: dict, where: Path) -> dict:
    """`info` with a string 'model' and a table of 'options', or an `InputError` naming `where`."""
    if not isinstance(info.get("model"), str):
        raise InputError(f"{where}: 'model' must be a model name (a string), got {info.get('model')!r}")
    if not isinstance(info.get("options", {}), dict):
        raise InputError(f"{where}: 'options' must be a JSON object of model options, got {info['options']!r}")
    return info


def read_weights_state(path: str | os.PathLike) -> dict:
    """The tensors of a ``.safetensors`` file as a float32 state dict; `InputError` when unreadable."""
    from safetensors.torch import load_file

    try:
        return {k: v.float() for k, v in load_file(str(path)).items()}
    except Exception as exc:
        raise InputError(f"{path}: corrupt weights file ({type(exc).__name__}: {exc})") from None


def check_state_fits(state: dict, model, message: str) -> None:
    """`InputError` (``message: missing ..., unexpected ..., wrong shape ...``) unless `state` has exactly
    `model`'s tensors with their shapes."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    extra = sorted(set(state) - set(expected))
    bad = sorted(k for k in set(expected) & set(state) if tuple(expected[k].shape) != tuple(state[k].shape))
    if missing or extra or bad:
        raise InputError(f"{message}: missing {missing[:3]}, unexpected {extra[:3]}, wrong shape {bad[:3]}")


def load_stored_model(path: str | os.PathLike, build, *, what: str = "weights file"):
    """The model stored at `path` (safetensors + JSON, as `save_weights` writes them), made by
    ``build(info)`` from the JSON, loaded and in eval mode, with ``weights_info`` (the JSON and the
    file's name); `InputError` for a missing file, one that is not safetensors, or tensors that do not
    fit. One sequence for every kind of stored network (the star networks, the refiner)."""
    path = Path(path)
    if not path.is_file():
        shipped = path.resolve().parent == WEIGHTS_DIR  # one of the package's own files is missing
        hint = " (the installed package is incomplete: reinstall iimdepth)" if shipped else ""
        raise InputError(f"{path}: {what} not found{hint}")
    info = read_weights_info(path)
    try:
        model = build(info)
    except InputError as exc:  # an unknown model or option recorded with the file: name the file
        raise naming(path, exc) from None
    state = read_weights_state(path)
    check_state_fits(state, model, f"{path}: tensors do not fit model {info.get('model')!r} with options "
                                   f"{info.get('options', {})}")
    model.load_state_dict(state)
    model.eval()
    model.weights_info = {**info, "file": path.name}
    return model


def load_weights(path: str | os.PathLike | None = None, *, device: str | None = "cpu"):
    """Build the network recorded with `path` (default: the shipped cnn3d2d weights) and load it (eval
    mode), on `device` (channels-last on a CPU: the layout oneDNN's kernels want).

    Raises `InputError` for a missing file, a file that is not safetensors, or tensors that do not fit
    the recorded model.
    """
    from iimdepth.models import build_model

    model = load_stored_model(DEFAULT_WEIGHTS if path is None else path,
                              lambda info: build_model(info["model"], **info.get("options", {})))
    dev = resolve_device(device)
    model = model.to(dev)
    if dev.type == "cpu":
        to_channels_last(model)
    return model


# -- prediction -------------------------------------------------------------------------------------
def _check_star_array(star: np.ndarray, model) -> np.ndarray:
    if not isinstance(star, np.ndarray) or star.ndim != 5 or star.shape[0] != 4:
        raise InputError(f"star must be a (4, N, C, H, W) array, got {getattr(star, 'shape', type(star).__name__)}")
    if star.shape[1] != model.n_views:
        raise InputError(f"the network reads {model.n_views} views per direction, the star has {star.shape[1]}")
    if not np.isfinite(star).all():
        n = int((~np.isfinite(star)).sum())
        raise InputError(f"the input views contain {n} NaN or infinite value(s)")
    return np.ascontiguousarray(star, np.float32)


def tile_spans(n: int, tile: int) -> list[tuple[int, int]]:
    """Split ``range(n)`` into consecutive spans of at most `tile` (nearly equal sizes)."""
    k = max(1, math.ceil(n / tile))
    edges = np.linspace(0, n, k + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def predict_star(
    model, star: np.ndarray, *, tile: int = 512, precision: str = "auto", device: str | None = None,
    progress: bool = False, fast: bool = True,
) -> np.ndarray:
    """Disparity ``(H, W)`` float32 (pixels per star step) of a star tensor ``(4, N, C, H, W)``.

    Parameters
    ----------
    model : a registered network (`iimdepth.models` contract)
    star : ndarray (4, N, C, H, W) float32
    tile : int, default 512
        Output tile side; inputs up to ``tile`` x ``tile`` run in one pass. Tiles overlap by the network's
        ``margin`` so the result does not depend on the tiling.
    precision : {"auto", "bf16", "fp32"}
    device : torch device string, default: the model's device
    fast : bool, default True
        On a CPU, run the paper's network through `iimdepth.models.fast_cpu.TwoStageCNN3D2D` (fused
        conv+ReLU, two tiled stages, tiles in parallel; bf16 weights in bf16; in fp32 equal to the model's
        forward to float rounding; docs/performance.md). ``fast=False``, other networks and other devices
        use the model's own forward (under autocast for bf16): the reference path.
    """
    import torch

    star = _check_star_array(star, model)
    if not isinstance(tile, (int, np.integer)) or tile < 1:
        raise InputError(f"tile must be a positive integer, got {tile!r}")
    dev = next(model.parameters()).device if device is None else resolve_device(device)
    if next(model.parameters()).device != dev:
        model = model.to(dev)
    prec = resolve_precision(precision, dev)
    _, n, c, h, w = star.shape
    # float64 accumulation without a float64 copy of the star (which would double its memory)
    mean = torch.from_numpy(star.mean(axis=(1, 2, 3, 4), dtype=np.float64).astype(np.float32))[None].to(dev)
    runner = model
    if fast and dev.type == "cpu":
        from iimdepth.models.fast_cpu import TwoStageCNN3D2D, supports_two_stage

        if supports_two_stage(model):
            runner = TwoStageCNN3D2D(model, tile=FAST_CPU_TILE, dtype=prec, workers=torch.get_num_threads())
    m = int(model.margin)
    out = np.empty((h, w), np.float32)
    spans = [(ys, xs) for ys in tile_spans(h, tile) for xs in tile_spans(w, tile)]
    from tqdm import tqdm

    was_training = model.training
    model.eval()
    try:
        # the fast path sets its own dtypes (its fp32 tail must not be autocast to bf16)
        with torch.inference_mode(), autocast(dev, prec if runner is model else "fp32"):
            for (y0, y1), (x0, x1) in tqdm(spans, desc="tiles", unit="tile", disable=not progress or len(spans) == 1,
                                           leave=False):
                a0, a1 = max(0, y0 - m), min(h, y1 + m)
                b0, b1 = max(0, x0 - m), min(w, x1 + m)
                x = torch.from_numpy(star[None, :, :, :, a0:a1, b0:b1].copy()).to(dev)
                y = runner(x, mean=mean).float()[0].cpu().numpy()
                out[y0:y1, x0:x1] = y[y0 - a0 : y1 - a0, x0 - b0 : x1 - b0]
    finally:
        model.train(was_training)
    return out


def choose_weights(weights: str | os.PathLike | None, device) -> tuple[Path, str]:
    """``(path, why)`` of the weights a `CNNMethod` loads.

    ``None`` / ``"auto"``: the paper's network, except where it would run in fp32 on a CPU
    (``IIMDEPTH_FP32=1`` included, so that the AVX2 emulation chooses as an AVX2 CPU does) and
    `SLIM_FOR_FP32_CPUS` is set: then the distilled slim one. ``"paper"`` / ``"slim"``: that one; else a
    path.
    """
    if weights is None or (isinstance(weights, str) and weights == "auto"):
        dev = resolve_device(device)
        slow = dev.type == "cpu" and resolve_precision("auto", dev) == "fp32"
        if slow and SLIM_FOR_FP32_CPUS:
            return SLIM_WEIGHTS, "auto: the slim network, as this CPU runs networks in fp32 (--weights paper: the paper's)"
        if slow:
            return PAPER_WEIGHTS, ("auto: the paper's network; in fp32 here the slim one does 1/4 of the work, less "
                                   "accurately (predict --weights slim, run -o weights=slim; "
                                   "docs/model_card_cnn3d2d_slim.md)")
        return PAPER_WEIGHTS, "auto: the paper's network"
    if isinstance(weights, str) and weights in NAMED_WEIGHTS:
        return NAMED_WEIGHTS[weights], f"--weights {weights}"
    return Path(weights), "weights file"


def _match_channels(views: np.ndarray, channels: int) -> np.ndarray:
    c = views.shape[-1]
    if c == channels:
        return views
    if channels == 3 and c == 1:
        return np.repeat(views, 3, axis=-1)
    if channels == 1 and c == 3:
        return (views @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
    raise InputError(f"the network reads {channels} channel(s); the light field has {c}")


class CNNMethod:
    """A trained network as a `DepthMethod`: ``estimate(lf, interval=None) -> (H, W)`` disparity.

    Parameters
    ----------
    name : str or None, default "cnn3d2d"
        The registered network the weights must hold; a weights file recorded for another network is
        refused (it would run that network under this name). ``None``: any network, named by its weights.
    weights : path or {"auto", "paper", "slim"}, optional
        A ``.safetensors`` file with its ``.json``, or a shipped network by name; default ``"auto"``
        (`choose_weights`: the paper's network; the slim one on CPUs that run networks in fp32 once
        `SLIM_FOR_FP32_CPUS` is set).
    precision : {"auto", "bf16", "fp32"}, default "auto"
    tile : int, default 512
    device : str, default "auto" (CUDA when present)
    progress : bool, default False
    tta : bool, default False
        Test-time augmentation: average the predictions of the 8 rotations/transposes of the whole light
        field (each mapped back), 8x the work (its scores: docs/model_card_cnn3d2d.md).
    """

    #: The largest |disparity| per star step the networks were trained on (-3..3 px, the synthetic
    #: training scenes at interval 1): an automatic interval keeps a known scene within it.
    star_step_limit = 3.0

    def __init__(self, *, name: str | None = "cnn3d2d", weights: str | os.PathLike | None = None,
                 precision: str = "auto", tile: int = 512, device: str = "auto", progress: bool = False,
                 tta: bool = False, model: Any = None) -> None:
        for key, value in (("tta", tta), ("progress", progress)):  # "False", a string, would switch it on
            if not isinstance(value, (bool, np.bool_)):
                raise InputError(f"{name or 'network'}: option {key} must be true or false, got {value!r}")
        if isinstance(tile, bool) or not isinstance(tile, (int, np.integer)) or tile < 16:
            raise InputError(f"{name or 'network'}: option tile must be an integer >= 16 (px), got {tile!r}")
        self.device = resolve_device(device)
        self.weights_choice = "model given"
        if model is None:
            path, self.weights_choice = choose_weights(weights, self.device)
            model = load_weights(path, device=str(self.device))  # builds the model its metadata records
            recorded = model.weights_info["model"]
            if name is not None and recorded != name:
                raise InputError(f"{path}: these weights are for model {recorded!r}, not {name!r}")
        self.model = model
        self.name = name or getattr(model, "registry_name", "network")
        self.precision = resolve_precision(precision, self.device)
        self.tile = tile
        self.progress = progress
        self.tta = bool(tta)

    @property
    def compute(self) -> dict:
        """The compute path of this network (`iimdepth.compute.compute_path`): device, precision, ISA."""
        from iimdepth.compute import compute_path

        info = getattr(self.model, "weights_info", {}) or {}
        return {**compute_path(str(self.device), self.precision),
                "weights": {"file": info.get("file", ""), "model": info.get("model", self.name),
                            "width": float(info.get("options", {}).get("width", getattr(self.model, "width", 1.0))),
                            "choice": self.weights_choice, "validation": recorded_validation(info)}}

    def estimate(self, lf: LightField, *, interval: int | None = None) -> np.ndarray:
        """Centre-view disparity in pixels per step of `lf`'s view grid (HCI convention)."""
        from iimdepth.epi import star_tensor

        if not isinstance(lf, LightField):
            raise InputError(f"estimate needs a LightField, got {type(lf).__name__}")
        n = self.model.n_views
        if lf.max_star_interval(n) < 1:
            raise InputError(
                f"the network reads a star of {n} views per direction, which needs a view grid of at least "
                f"{n}x{n}; this light field has {lf.grid[0]}x{lf.grid[1]} views"
            )
        star = lf.star(n_views=n, interval=interval, step_limit=self.star_step_limit)
        if not np.isfinite(star.views).all():  # only the star is read (a star-only folder's other views are NaN)
            bad = int((~np.isfinite(star.views)).sum())
            raise InputError(f"the light field's star views contain {bad} NaN or infinite value(s)")
        if not self.tta:
            t = star_tensor(_match_channels(star.views, self.model.channels))
            d = predict_star(self.model, t, tile=self.tile, precision=self.precision, progress=self.progress)
            return d / np.float32(star.interval)
        from tqdm.auto import tqdm

        acc = np.zeros(lf.size, np.float64)
        # transform the whole light field, extract the star, map back
        present = lf.views_present
        for g in tqdm(range(N_DIHEDRAL), desc="tta", unit="pass", disable=not self.progress, leave=False):
            # the angular axes turn as the spatial ones, so the map of present views (a star-only folder's
            # others are NaN) turns as a map does
            views, present_g, _ = dihedral(lf.views, present, g)
            s_g = LightField(np.ascontiguousarray(views), meta={"views_present": np.ascontiguousarray(present_g)}
                             ).star(n_views=n, interval=star.interval)
            t = star_tensor(_match_channels(s_g.views, self.model.channels))
            d = predict_star(self.model, t, tile=self.tile, precision=self.precision)
            acc += dihedral_inverse_map(d, g)
        return (acc / N_DIHEDRAL).astype(np.float32) / np.float32(star.interval)


def cnn3d2d_method(**options: Any) -> CNNMethod:
    """Factory for `iimdepth.methods` (``get_method("cnn3d2d", weights=..., precision=...)``)."""
    return CNNMethod(**options)
