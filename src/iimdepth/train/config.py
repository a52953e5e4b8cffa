"""Training configuration: frozen dataclasses loaded from TOML, every key checked.

A config file has the sections ``[model]``, ``[data]`` (with ``[[data.sources]]``), ``[augment]``,
``[train]`` and ``[validation]``; any key not listed here is an `InputError` naming the file, section and
key, so a typo never silently falls back to a default. Paths are resolved against the config file's
folder. ``configs/cnn3d2d_cpu.toml`` is the config of the shipped weights.

Defaults are the paper's: 32 x 32 patches at stride 13, batch 32, Adam at 0.0004 decayed by 0.9 every
100 epochs, MAE loss, 2000 epochs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from iimdepth.errors import InputError, finite_number
from iimdepth.io.tomlfile import read_toml


@dataclass(frozen=True)
class ModelConfig:
    name: str = "cnn3d2d"
    options: dict = field(default_factory=dict)  # keyword options of the model constructor


@dataclass(frozen=True)
class SourceConfig:
    """One data source: ``kind = "synthetic"`` (generated with `iimdepth.synth.generate` and cached) or
    ``kind = "hci"`` (HCI-format scene folders)."""

    kind: str
    # synthetic
    count: int = 0
    seed: int = 0
    size: int = 256
    family: str = "benchmark"
    disparity_range: tuple[float, ...] = ()  # (min, max) px per view step; () = the generator's default
    # hci
    paths: tuple[str, ...] = ()
    # Pseudo-labels for hci folders without GT (`iimdepth.train.distill.with_method_targets`): the name of a
    # depth method of `iimdepth.methods` whose estimate of the folder is the target, only on the `keep`
    # fraction of its pixels of highest confidence. "" = the folder's own GT.
    targets: str = ""
    target_options: dict = field(default_factory=dict)  # keyword options of that method (e.g. tta = true)
    keep: float = 1.0
    # Sampling weight: patches are drawn in proportion to a scene's area times this.
    weight: float = 1.0


@dataclass(frozen=True)
class DataConfig:
    sources: tuple[SourceConfig, ...] = ()
    cache: str = "cache/scenes"
    n_views: int = 9
    interval: int = 1
    patch: int = 32
    stride: int = 13
    sampling: str = "random"  # "grid": the paper's stride-13 grid, shuffled; "random": random positions
    context: int = 4  # real pixels around each patch (the network's 4 px padding is then not needed)
    patches_per_epoch: int = 0  # 0 = all grid patches of all scenes (the paper's epoch)
    # Processes that draw the batches (and render missing scenes) beside the training step; 0 = in the
    # training process, whose patch stream a resume continues exactly. With workers a resume draws a new
    # stream (seeded by the step), and "grid" sampling is refused (each worker would walk its own grid).
    # For a GPU, whose steps outrun one process's ~150-300 patches/s; on the 2-core CPU keep 0.
    workers: int = 0
    # Distillation (`iimdepth.train.distill`): a .safetensors network whose whole-image predictions replace
    # every scene's ground truth as the target; hci sources may then lack GT (star-only folders). "" = GT.
    teacher: str = ""


@dataclass(frozen=True)
class AugmentConfig:
    geometric: bool = True  # the 8 rotations/transposes/flips of the whole 4D light field
    negate: bool = False  # reverse the view grid (disparity changes sign)
    scale_prob: float = 0.0
    scale_range: tuple[float, float] = (0.5, 1.0)  # spatial scale factor; disparity scales with it
    colour: float = 0.1  # per-channel gain jitter (+- fraction)
    brightness: float = 0.2  # global gain jitter (+- fraction)
    gamma: tuple[float, float] = (0.8, 1.25)
    grey_prob: float = 0.1  # probability of turning the light field grey (kept 3 channels)
    noise: float = 0.01  # max std of additive Gaussian noise, per view


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 2000
    batch_size: int = 32
    lr: float = 4e-4
    lr_decay: float = 0.9
    lr_decay_every: int = 100  # epochs
    warmup_steps: int = 0
    loss: str = "mae"
    bf16: bool = True  # bf16 autocast (CPU with AMX/AVX512-BF16, CUDA); fp32 when unsupported
    threads: int = 0  # torch.set_num_threads (0 = leave torch's default)
    seed: int = 0
    out: str = "runs/cnn3d2d"
    checkpoint_minutes: float = 5.0
    max_minutes: float = 0.0  # stop (with a checkpoint) after this much wall time in one session; 0 = no limit
    # total budget over all sessions of a run (the checkpoint's time in training steps; validation is not
    # counted): a run split across sessions with --resume stops at the same budget as one uninterrupted
    # run; 0 = no limit
    budget_minutes: float = 0.0
    device: str = "auto"  # "auto" (CUDA when present), "cpu", "cuda"
    channels_last: bool = False
    grad_clip: float = 0.0
    # Exponential moving average of the weights, decay per step (0 = off): validation, best.pt and the
    # export use the average. At a plateau the last iterate wanders with the step noise (the validation
    # of a converged stage swings by several points from epoch to epoch); the average sits in the middle.
    ema: float = 0.0
    # Start from the weights of an earlier run (its checkpoint.pt / best.pt, or a .safetensors export)
    # instead of a fresh initialisation: a second training stage with its own data and schedule. The
    # optimiser, epoch count and learning-rate schedule start fresh; "" = fresh initialisation.
    init: str = ""
    # With init: cut a wider network's weights down to the configured widths (the filters of largest L1
    # norm, `iimdepth.models.paper.pruned_state`) instead of requiring the same shapes; cnn3d2d only.
    init_prune: bool = False


@dataclass(frozen=True)
class ValidationConfig:
    scenes: tuple[str, ...] = ()
    border: int = 15
    every: int = 1  # epochs
    tile: int = 512


@dataclass(frozen=True)
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    path: str = ""  # the file it came from

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("path")
        return d

    def math_dict(self) -> dict:
        """`to_dict` without the settings that do not change what is computed (threads, memory layout,
        device, checkpoint cadence, time budget, run folder, validation tile): a run may be resumed with
        other values of these (another machine, a GPU, another time budget)."""
        return strip_runtime(self.to_dict())

    def digest(self) -> str:
        """A short hash of the settings that define the result (`math_dict`)."""
        return hashlib.sha256(json.dumps(self.math_dict(), sort_keys=True).encode()).hexdigest()[:12]


#: Settings that change speed or bookkeeping, not the trained weights.
RUNTIME_KEYS = {"data": ("workers",),
                "train": ("threads", "channels_last", "checkpoint_minutes", "max_minutes", "budget_minutes",
                           "device", "out"),
                "validation": ("tile",)}


#: (test, what it must be) per numeric key, checked at load (NaN and inf always refused): values that
#: would otherwise fail after the data are prepared (every = 0), never validate (tile = 0) or act as
#: another value without a word (lr_decay_every = 0 as 1, patches_per_epoch = -5 as 1 step).
_POSITIVE, _NONNEG = (lambda v: v > 0, "a positive number"), (lambda v: v >= 0, "a number >= 0")
_TRAIN_RANGES = {"lr": _POSITIVE, "lr_decay": (lambda v: 0 < v <= 1, "in (0, 1]"),
                 "lr_decay_every": (lambda v: v >= 1, "an integer >= 1"), "warmup_steps": _NONNEG,
                 "threads": (lambda v: 0 <= v <= 1024, "an integer in 0..1024"), "checkpoint_minutes": _POSITIVE,
                 "max_minutes": _NONNEG, "budget_minutes": _NONNEG, "grad_clip": _NONNEG,
                 "ema": (lambda v: 0 <= v < 1, "a decay in [0, 1) (0 = off)")}
_DATA_RANGES = {"patches_per_epoch": _NONNEG}
_AUGMENT_RANGES = {"scale_prob": (lambda v: 0 <= v <= 1, "a probability in [0, 1]"),
                   "grey_prob": (lambda v: 0 <= v <= 1, "a probability in [0, 1]"),
                   "colour": (lambda v: 0 <= v < 1, "a fraction in [0, 1)"),
                   "brightness": (lambda v: 0 <= v < 1, "a fraction in [0, 1)"),
                   "noise": (lambda v: 0 <= v <= 0.5, "in [0, 0.5]")}
_VALIDATION_RANGES = {"border": _NONNEG, "every": (lambda v: v >= 1, "an integer >= 1"),
                      "tile": (lambda v: v >= 16, "an integer >= 16")}


def strip_runtime(d: dict) -> dict:
    d = json.loads(json.dumps(d))
    for sec, keys in RUNTIME_KEYS.items():
        for k in keys:
            d.get(sec, {}).pop(k, None)
    return d


_SECTIONS = {"model": ModelConfig, "data": DataConfig, "augment": AugmentConfig, "train": TrainConfig,
             "validation": ValidationConfig}


def _build(cls: type, values: dict, where: str) -> Any:
    if not isinstance(values, dict):
        raise InputError(f"{where}: must be a table, got {type(values).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(fields))}")
    missing = sorted(k for k, f in fields.items() if f.default is dataclasses.MISSING
                     and f.default_factory is dataclasses.MISSING and k not in values)
    if missing:
        raise InputError(f"{where}: needs {', '.join(missing)}")
    kwargs = {}
    for k, v in values.items():
        default = fields[k].default if fields[k].default is not dataclasses.MISSING else None
        if isinstance(default, tuple) or k in ("paths", "scenes", "sources"):
            if not isinstance(v, list):
                raise InputError(f"{where}: {k} must be a list, got {v!r}")
            v = tuple(v)
        elif isinstance(default, bool):
            if not isinstance(v, bool):
                raise InputError(f"{where}: {k} must be true or false, got {v!r}")
        elif isinstance(default, (int, float)) and not isinstance(default, bool):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputError(f"{where}: {k} must be a number, got {v!r}")
            if isinstance(default, int) and not isinstance(v, int):
                raise InputError(f"{where}: {k} must be an integer, got {v!r}")
        elif isinstance(default, str) and not isinstance(v, str):
            raise InputError(f"{where}: {k} must be a string, got {v!r}")
        kwargs[k] = v
    return cls(**kwargs)


def _synthetic_origin(folder: str) -> tuple[str, str | None, int]:
    """``(folder, family, seed)`` of a scene that `iimdepth synth` wrote (its scene.json), else family None."""
    try:
        scene = json.loads((Path(folder) / "scene.json").read_text()).get("scene", {})
        return folder, str(scene["family"]), int(scene["seed"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return folder, None, -1


def _check_method_targets(src: SourceConfig, where: str) -> None:
    """`InputError` unless `src`'s pseudo-label settings make sense (an hci source, a known method, its
    options, 0 < keep <= 1): at load, not after the scenes are read."""
    if src.kind != "hci" or not src.targets:
        raise InputError(f"{where}: targets, target_options and keep belong to an hci source with "
                         f"targets = '<method>'")
    from iimdepth import methods

    if src.targets not in methods.available():
        raise InputError(f"{where}: targets must be a method ({', '.join(methods.available())}), got {src.targets!r}")
    if not isinstance(src.target_options, dict):
        raise InputError(f"{where}: target_options must be a table, got {src.target_options!r}")
    names = methods.option_names(src.targets)
    bad = sorted(k for k in src.target_options if names is not None and k not in names)
    if bad:
        raise InputError(f"{where}: target_options {', '.join(bad)} are not options of {src.targets!r} "
                         f"({', '.join(names)})")
    if not (finite_number(src.keep) and 0 < src.keep <= 1):
        raise InputError(f"{where}: keep must be in (0, 1], got {src.keep!r}")
    if not methods.gives_confidence(src.targets):
        raise InputError(f"{where}: targets = {src.targets!r} gives no confidence, which the pseudo-labels need "
                         f"(keep its most confident pixels); methods that give one: "
                         f"{', '.join(n for n in methods.available() if methods.gives_confidence(n))}")


def _resolve(base: Path, p: str, where: str = "config") -> str:
    if not isinstance(p, str) or not p:
        raise InputError(f"{where}: a path must be a non-empty string, got {p!r}")
    q = Path(os.path.expanduser(p))
    return str(q if q.is_absolute() else (base / q).resolve())


def load_config(path: str | os.PathLike, *, overrides: dict | None = None, raw: dict | None = None) -> Config:
    """Read a TOML training config; `InputError` for a missing/invalid file, unknown keys or bad values.

    Relative paths (sources, cache, out, validation scenes) are resolved against the config's folder's
    parent when the config lives in a ``configs/`` folder (the repository root), else its own folder.
    `raw`: the file's parsed content, where the caller has read it already.
    """
    path = Path(path)
    raw = read_toml(path, what="config file") if raw is None else raw
    return config_from_dict(raw, where=str(path), base=_base_dir(path), overrides=overrides, path=str(path))


def _base_dir(path: Path) -> Path:
    parent = path.resolve().parent
    return parent.parent if parent.name == "configs" else parent


def config_from_dict(
    raw: dict, *, where: str = "config", base: str | os.PathLike = ".", overrides: dict | None = None,
    path: str = "",
) -> Config:
    """Build a `Config` from a dict shaped like the TOML file (see `load_config`)."""
    base = Path(base)
    raw = json.loads(json.dumps(raw))  # deep copy
    for dotted, value in (overrides or {}).items():
        sec, _, key = dotted.partition(".")
        if not isinstance(raw.setdefault(sec, {}), dict):
            raise InputError(f"{where} [{sec}]: must be a table, got {type(raw[sec]).__name__}")
        raw[sec][key] = value
    unknown = sorted(set(raw) - set(_SECTIONS))
    if unknown:
        raise InputError(f"{where}: unknown section(s) {', '.join(unknown)}; allowed: {', '.join(_SECTIONS)}")
    for sec, value in raw.items():
        if not isinstance(value, dict):
            raise InputError(f"{where} [{sec}]: must be a table, got {type(value).__name__}")
    model_raw = dict(raw.get("model", {}))
    name = model_raw.pop("name", "cnn3d2d")
    if not isinstance(name, str):
        raise InputError(f"{where} [model]: name must be a string, got {name!r}")
    from iimdepth.models import build_model, model_class

    try:
        cls = model_class(name)  # InputError for an unknown model
    except InputError as exc:
        raise InputError(f"{where} [model]: {exc}") from None
    try:
        build_model(name, **model_raw)  # unknown or bad options -> InputError now, not after data prep
    except InputError as exc:
        raise InputError(f"{where} [model]: {exc}") from None
    del cls
    model = ModelConfig(name=name, options=model_raw)

    data_raw = dict(raw.get("data", {}))
    sources_raw = data_raw.pop("sources", [])
    if not isinstance(sources_raw, list):
        raise InputError(f"{where} [data]: sources must be an array of tables ([[data.sources]])")
    sources = []
    for i, s in enumerate(sources_raw):
        src = _build(SourceConfig, s, f"{where} [[data.sources]] #{i + 1}")
        if src.kind not in ("synthetic", "hci"):
            raise InputError(f"{where} [[data.sources]] #{i + 1}: kind must be 'synthetic' or 'hci', got {src.kind!r}")
        if src.kind == "synthetic" and src.count < 1:
            raise InputError(f"{where} [[data.sources]] #{i + 1}: a synthetic source needs count >= 1")
        if src.disparity_range and (len(src.disparity_range) != 2
                                    or not all(finite_number(t) for t in src.disparity_range)
                                    or not src.disparity_range[0] < src.disparity_range[1]):
            raise InputError(f"{where} [[data.sources]] #{i + 1}: disparity_range must be [min, max] with min < max")
        if not (finite_number(src.weight) and src.weight > 0):
            raise InputError(f"{where} [[data.sources]] #{i + 1}: weight must be > 0, got {src.weight!r}")
        if src.targets or src.keep != 1.0 or src.target_options:
            _check_method_targets(src, f"{where} [[data.sources]] #{i + 1}")
        if src.kind == "hci":
            if not src.paths:
                raise InputError(f"{where} [[data.sources]] #{i + 1}: an hci source needs paths = [...]")
            src = dataclasses.replace(src, paths=tuple(_resolve(base, p, f"{where} [[data.sources]] #{i + 1} paths")
                                                       for p in src.paths))
            from iimdepth.models.inference import NAMED_WEIGHTS

            w = src.target_options.get("weights")
            if isinstance(w, str) and w != "auto" and w not in NAMED_WEIGHTS:  # a weights file, as the paths
                src = dataclasses.replace(src, target_options={**src.target_options, "weights": _resolve(base, w)})
        sources.append(src)
    data = _build(DataConfig, data_raw, f"{where} [data]")
    data = dataclasses.replace(data, sources=tuple(sources), cache=_resolve(base, data.cache),
                               teacher=_resolve(base, data.teacher) if data.teacher else "")
    if data.teacher and not Path(data.teacher).is_file():
        raise InputError(f"{where} [data]: teacher {data.teacher}: no such weights file")
    if data.teacher and any(s.targets for s in data.sources):
        raise InputError(f"{where} [data]: teacher replaces every scene's target; it cannot be combined with "
                         f"a source's targets = '<method>'")
    if data.sampling not in ("grid", "random"):
        raise InputError(f"{where} [data]: sampling must be 'grid' or 'random', got {data.sampling!r}")
    if data.patch < 8 or data.stride < 1 or data.context < 0:
        raise InputError(f"{where} [data]: need patch >= 8, stride >= 1, context >= 0")
    if not isinstance(data.workers, int) or data.workers < 0:
        raise InputError(f"{where} [data]: workers must be an integer >= 0, got {data.workers!r}")
    if data.workers and data.sampling == "grid":
        raise InputError(f"{where} [data]: workers > 0 needs sampling = 'random' (each worker would walk the "
                         f"whole grid on its own)")

    aug = _build(AugmentConfig, raw.get("augment", {}), f"{where} [augment]")
    for k in ("scale_range", "gamma"):
        v = getattr(aug, k)
        if len(v) != 2 or not all(finite_number(t) and t > 0 for t in v) or v[0] > v[1]:
            raise InputError(f"{where} [augment]: {k} must be [low, high] with 0 < low <= high, got {list(v)}")
    aug = dataclasses.replace(aug, scale_range=tuple(float(t) for t in aug.scale_range),
                              gamma=tuple(float(t) for t in aug.gamma))

    train = _build(TrainConfig, raw.get("train", {}), f"{where} [train]")
    train = dataclasses.replace(train, out=_resolve(base, train.out),
                                init=_resolve(base, train.init) if train.init else "")
    if train.init_prune and not (train.init and name == "cnn3d2d"):
        raise InputError(f"{where} [train]: init_prune needs init = <weights> and [model] name = 'cnn3d2d'")
    if train.loss not in ("mae",):
        raise InputError(f"{where} [train]: loss must be 'mae', got {train.loss!r}")
    if train.device not in ("auto", "cpu", "cuda"):
        raise InputError(f"{where} [train]: device must be 'auto', 'cpu' or 'cuda', got {train.device!r}")
    for key, ok in (("batch_size", train.batch_size >= 1), ("epochs", train.epochs >= 1)):
        if not ok:
            raise InputError(f"{where} [train]: {key} must be an integer >= 1, got {getattr(train, key)!r}")

    val = _build(ValidationConfig, raw.get("validation", {}), f"{where} [validation]")
    val = dataclasses.replace(val, scenes=tuple(_resolve(base, p, f"{where} [validation] scenes") for p in val.scenes))
    for section, obj, rules in (("data", data, _DATA_RANGES), ("augment", aug, _AUGMENT_RANGES),
                                ("train", train, _TRAIN_RANGES), ("validation", val, _VALIDATION_RANGES)):
        for key, (ok, what) in rules.items():
            v = getattr(obj, key)
            if not (finite_number(v) and ok(v)):  # NaN, inf, 400-digit and out-of-range values refused at load
                raise InputError(f"{where} [{section}]: {key} must be {what}, got {v!r:.80}")
    if data.n_views < 3 or data.n_views % 2 == 0 or data.interval < 1:
        raise InputError(f"{where} [data]: need an odd n_views >= 3 and interval >= 1, got {data.n_views} / "
                         f"{data.interval}")
    from iimdepth.synth import FAMILIES

    for i, src in enumerate(data.sources):
        if src.kind == "synthetic":
            if src.seed < 0 or not 16 <= src.size <= 8192:
                raise InputError(f"{where} [[data.sources]] #{i + 1}: need seed >= 0 and 16 <= size <= 8192, got "
                                 f"{src.seed} / {src.size}")
            if src.family not in FAMILIES:
                raise InputError(f"{where} [[data.sources]] #{i + 1}: family must be one of {', '.join(FAMILIES)}, "
                                 f"got {src.family!r}")
    train_paths = {Path(p).resolve() for s in data.sources for p in s.paths}
    leaked = sorted(str(p) for p in train_paths & {Path(v).resolve() for v in val.scenes})
    leaked += [f"{v} (synthetic seed {seed}, {family})" for v, family, seed in map(_synthetic_origin, val.scenes)
               if any(s.kind == "synthetic" and s.family == family and s.seed <= seed < s.seed + s.count
                      for s in data.sources)]
    if leaked:
        raise InputError(f"{where}: validation scene(s) {', '.join(leaked)} are also training data; "
                         f"a validation scene must never be trained on")
    return Config(model=model, data=data, augment=aug, train=train, validation=val, path=path)
