"""Training data: scenes from the config's sources, cached on disk, and a patch sampler.

Scenes are stored once as ``views.npy`` (uint8 ``(V, U, H, W, C)``, as 8-bit as the benchmark's PNGs)
and ``disparity.npy`` (float32 ``(H, W)``), plus ``mask.npy`` when the source gives one, in
``<cache>/<key>/``; training memory-maps them, so a run neither re-renders nor holds every scene in RAM.

Synthetic scenes come from ``iimdepth.synth.generate(seed, size=..., views=..., family=...)``; their cache
key holds the seed, size, views and family; ``info.json`` records a hash of the synth package's source
and loading a scene rendered by another version warns (delete the cache folder to re-render), so that a
run resumed after an edit of the generator keeps training on the same scenes. HCI folders are read with `iimdepth.io.hci.read_hci`.

The sampler cuts a patch (with context) of a scene, augments the *crop of the whole 4D light field*
(`iimdepth.train.augment`), then extracts the star: ``(4, N, C, P + 2c, P + 2c)`` and GT ``(P, P)``.
Cropping first and transforming the crop equals transforming the light field and cropping the
transformed location, and costs a fraction of it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from iimdepth.epi import crop_with_context, patch_origins, star_views_from_lf
from iimdepth.errors import InputError
from iimdepth.lightfield import N_DIHEDRAL, LightField, dihedral, negate
from iimdepth.train.cache import load_cached_array
from iimdepth.train import augment as aug


@dataclass
class Scene:
    name: str
    views: np.ndarray  # (V, U, H, W, C) uint8 or float32 (memory-mapped)
    disparity: np.ndarray  # (H, W) float32
    mask: np.ndarray | None = None  # (H, W) bool: where the GT counts
    weight: float = 1.0  # sampling weight per pixel (the source's ``weight``)

    @property
    def size(self) -> tuple[int, int]:
        return self.disparity.shape


_WARNED: list = []


def _synth_hash() -> str:
    import iimdepth.synth as synth

    h = hashlib.sha256()
    for p in sorted(Path(synth.__file__).parent.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:10]


def _save_scene(folder: Path, lf: LightField, mask: np.ndarray | None, info: dict) -> None:
    """One cached scene, whole or not at all (`iimdepth.io.atomic.atomic_dir`: a writer's own temporary
    folder, swapped in; the umask's permissions, not mkdtemp's 0700, so that a shared cache is readable)."""
    from iimdepth.io.atomic import atomic_dir
    from iimdepth.io.images import to_uint

    with atomic_dir(folder, overwrite=True) as tmp:
        np.save(tmp / "views.npy", to_uint(lf.views, 8))
        np.save(tmp / "disparity.npy", lf.disparity.astype(np.float32))
        if mask is not None:
            np.save(tmp / "mask.npy", mask.astype(bool))
        (tmp / "info.json").write_text(json.dumps(info, indent=1))


def _load_scene(folder: Path, name: str) -> Scene:
    views = load_cached_array(folder / "views.npy", mmap=True)
    disp = load_cached_array(folder / "disparity.npy")
    mask = load_cached_array(folder / "mask.npy") if (folder / "mask.npy").exists() else None
    if views.ndim != 5 or disp.ndim != 2 or views.shape[2:4] != disp.shape or (
            mask is not None and mask.shape != disp.shape):
        raise InputError(f"{folder}: cached views {views.shape}, disparity {disp.shape}"
                         f"{'' if mask is None else f', mask {mask.shape}'} do not fit together; delete the folder")
    return Scene(name=name, views=views, disparity=disp, mask=mask)


def _lf_mask(lf: LightField) -> np.ndarray | None:
    for key in ("mask", "valid", "gt_mask"):
        m = lf.meta.get(key) if isinstance(lf.meta, dict) else None
        if isinstance(m, np.ndarray) and m.shape == lf.size:
            return m.astype(bool)
    return None


def synthetic_key(seed: int, *, size: int, views: int, family: str, disparity_range=None, **_) -> str:
    """The cache folder name of a synthetic scene."""
    rng_txt = "" if not disparity_range else f"-d{disparity_range[0]:g}_{disparity_range[1]:g}"
    return f"synth-{family}-{size}px-{views}v{rng_txt}-seed{seed}"


def synthetic_scene(seed: int, *, size: int, views: int, family: str, cache: str | os.PathLike,
                    disparity_range: tuple[float, float] | None = None) -> Scene:
    """Generate (or load from `cache`) the synthetic scene of `seed`."""
    try:
        from iimdepth.synth import generate
    except ImportError as exc:  # pragma: no cover - the synth package is part of iimdepth
        raise InputError(f"synthetic data source needs iimdepth.synth.generate ({exc})") from None
    key = synthetic_key(seed, size=size, views=views, family=family, disparity_range=disparity_range)
    folder = Path(cache) / key
    if (folder / "disparity.npy").exists():
        info = json.loads((folder / "info.json").read_text()) if (folder / "info.json").exists() else {}
        if info.get("synth_hash") not in (None, _synth_hash()) and not _WARNED:
            import warnings

            _WARNED.append(True)
            warnings.warn(f"{folder} (and maybe others): rendered by another version of iimdepth.synth (delete the "
                          f"cache folder to re-render)", stacklevel=2)
    else:
        kw = {"disparity_range": tuple(disparity_range)} if disparity_range else {}
        lf = generate(seed, size=size, views=views, family=family, **kw)
        if lf.disparity is None:
            raise InputError(f"iimdepth.synth.generate(seed={seed}) returned no GT disparity")
        _save_scene(folder, lf, _lf_mask(lf), {"seed": seed, "size": size, "views": views, "family": family,
                                                  "synth_hash": _synth_hash()})
    return _load_scene(folder, key)


def hci_scene(path: str | os.PathLike, *, cache: str | os.PathLike, require_gt: bool = True) -> Scene:
    """Read (or load from `cache`) an HCI-format scene folder with GT disparity (without, when not
    `require_gt`: its disparity is then NaN, for distillation targets; a star-only folder's missing
    views are stored as 0 and never read by the star)."""
    from iimdepth.io.hci import read_hci

    from iimdepth.pipeline import input_fingerprint

    path = Path(path).resolve()
    if not path.is_dir():
        raise InputError(f"{path}: no such scene folder")
    # The folder's path and its files' names, sizes and times name the cache entry (and the scene, which
    # names its teacher maps and pseudo-labels): a folder of the same name elsewhere, or one whose files
    # changed, is another scene.
    stamp = hashlib.sha256(f"{path}\0{input_fingerprint(path)}".encode()).hexdigest()[:10]
    key = f"hci-{path.name}-{stamp}"
    folder = Path(cache) / key
    need_gt = f"{path}: a training scene needs gt_disp_lowres.pfm (or [data] teacher, or the source's targets)"
    if not (folder / "disparity.npy").exists():
        lf = read_hci(path)
        if lf.disparity is None and require_gt:
            raise InputError(need_gt)
        mask = _lf_mask(lf)  # before the rebuild below, which leaves the metadata behind
        if lf.disparity is None or not lf.views_present.all():
            lf = LightField(np.nan_to_num(lf.views, nan=0.0),
                            disparity=np.full(lf.size, np.nan, np.float32) if lf.disparity is None else lf.disparity)
        _save_scene(folder, lf, mask, {"source": str(path)})
    scene = _load_scene(folder, key)
    if require_gt and not np.isfinite(scene.disparity).any():  # cached without GT for targets or a teacher
        raise InputError(need_gt)
    return scene


def _check_writable(folder: Path) -> None:
    """`InputError` unless files can be made in `folder` (created if missing): before any work."""
    import tempfile

    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise InputError(f"{folder}: the [data] cache folder cannot be written ({exc.strerror or exc})") from None


def _render_job(job: tuple) -> None:
    """Render one synthetic scene into the cache (a process-pool job of `load_scenes`)."""
    seed, kw = job
    synthetic_scene(seed, **kw)


def load_scenes(data_cfg, *, progress: bool = True) -> list[Scene]:
    """All scenes of the config's ``[[data.sources]]`` (generating/caching what is missing; with
    ``[data] workers`` the missing synthetic scenes are rendered in that many processes first)."""
    from tqdm import tqdm

    jobs = []
    for src in data_cfg.sources:
        if src.kind == "synthetic":
            for i in range(src.count):
                jobs.append(("synthetic", src, src.seed + i))
        else:
            for p in src.paths:
                jobs.append(("hci", src, p))
    if not jobs:
        raise InputError("the config has no training data: add [[data.sources]]")
    _check_writable(Path(data_cfg.cache))
    views = (data_cfg.n_views - 1) * data_cfg.interval + 1
    if views > 31 and any(kind == "synthetic" for kind, _, _ in jobs):  # synth's largest grid, said in config keys
        raise InputError(f"[data] n_views = {data_cfg.n_views} at interval = {data_cfg.interval} needs synthetic "
                         f"scenes of {views}x{views} views; the renderer makes at most 31x31: lower one of them")

    def synth_kw(src) -> dict:
        return {"size": src.size, "views": views, "family": src.family, "cache": data_cfg.cache,
                "disparity_range": src.disparity_range or None}

    missing = [(arg, synth_kw(src)) for kind, src, arg in jobs
               if kind == "synthetic" and not (Path(data_cfg.cache) / synthetic_key(arg, **synth_kw(src))
                                               / "disparity.npy").exists()]
    if data_cfg.workers > 1 and len(missing) > 1:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(min(data_cfg.workers, len(missing)))
        try:
            list(tqdm(pool.imap_unordered(_render_job, missing), total=len(missing), desc="render", unit="scene",
                      disable=not progress, leave=False))
            pool.close()
        except BaseException:  # an interrupt or a failed render: no worker renders on after this process
            pool.terminate()
            raise
        finally:
            pool.join()
    scenes = []
    for kind, src, arg in tqdm(jobs, desc="scenes", unit="scene", disable=not progress, leave=False):
        if kind == "synthetic":
            scene = synthetic_scene(arg, **synth_kw(src))
        else:
            scene = hci_scene(arg, cache=data_cfg.cache, require_gt=not (data_cfg.teacher or src.targets))
            if src.targets:
                from iimdepth.train.distill import with_method_targets

                scene = with_method_targets(scene, arg, src.targets, dict(src.target_options), keep=src.keep,
                                            cache=data_cfg.cache)
        scenes.append(dataclasses.replace(scene, weight=float(src.weight)))
    for s in scenes:
        V, U = s.views.shape[:2]
        if min(V, U) < views:
            raise InputError(
                f"scene {s.name}: {V}x{U} views, but a star of {data_cfg.n_views} views at interval "
                f"{data_cfg.interval} needs {views}x{views}"
            )
        if min(s.size) < data_cfg.patch:
            raise InputError(f"scene {s.name}: {s.size[0]}x{s.size[1]} px is smaller than the patch {data_cfg.patch}")
    if data_cfg.teacher:
        from iimdepth.train.distill import with_teacher_targets

        scenes = with_teacher_targets(scenes, data_cfg.teacher, cache=data_cfg.cache, interval=data_cfg.interval,
                                      progress=progress)
    for s in scenes:  # a scene that could only ever add zero to the loss is a mistake, not data
        valid = np.isfinite(s.disparity) if s.mask is None else (np.isfinite(s.disparity) & s.mask)
        if not valid.any():
            raise InputError(f"scene {s.name}: no pixel has a target (its disparity is all NaN or its mask all "
                             f"false); delete its cache folder in {data_cfg.cache} or the source")
    return scenes


class PatchSampler:
    """Draws augmented training samples from scenes.

    Parameters
    ----------
    scenes : list of Scene
    data_cfg, aug_cfg : the config's ``[data]`` and ``[augment]``
    seed : int
        Seed of this sampler's generator (each DDP rank uses its own).
    """

    def __init__(self, scenes: list[Scene], data_cfg, aug_cfg, *, seed: int = 0) -> None:
        self.scenes = scenes
        self.data = data_cfg
        self.aug = aug_cfg
        self.rng = np.random.default_rng(seed)
        self.grid = [
            (i, y, x)
            for i, s in enumerate(scenes)
            for (y, x) in patch_origins(*s.size, patch=data_cfg.patch, stride=data_cfg.stride)
        ]
        self._order: np.ndarray | None = None
        self._pos = 0
        areas = np.array([s.size[0] * s.size[1] * s.weight for s in scenes], np.float64)
        self._p = areas / areas.sum()

    @property
    def grid_patches(self) -> int:
        """Number of patches of the paper's stride grid over all scenes (the paper's epoch)."""
        return len(self.grid)

    def state(self) -> dict:
        return {"rng": self.rng.bit_generator.state, "pos": self._pos,
                "order": None if self._order is None else self._order.tolist()}

    def set_state(self, st: dict) -> None:
        self.rng.bit_generator.state = st["rng"]
        self._pos = st["pos"]
        self._order = None if st["order"] is None else np.array(st["order"], np.int64)

    def _next_origin(self) -> tuple[int, int, int]:
        if self.data.sampling == "grid":
            if self._order is None or self._pos >= len(self._order):
                self._order = self.rng.permutation(len(self.grid))
                self._pos = 0
            i, y, x = self.grid[self._order[self._pos]]
            self._pos += 1
            return i, y, x
        i = int(self.rng.choice(len(self.scenes), p=self._p))
        h, w = self.scenes[i].size
        p = self.data.patch
        return i, int(self.rng.integers(0, h - p + 1)), int(self.rng.integers(0, w - p + 1))

    def sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One sample: star tensor ``(4, N, C, S, S)`` (S = patch + 2 context), GT ``(P, P)``, mask ``(P, P)``."""
        d, a = self.data, self.aug
        i, y, x = self._next_origin()
        s = self.scenes[i]
        P, c = d.patch, d.context
        S = P + 2 * c
        scale = 1.0
        if a.scale_prob > 0 and self.rng.random() < a.scale_prob:
            lo, hi = a.scale_range
            scale = float(np.exp(self.rng.uniform(np.log(lo), np.log(hi))))
        if scale != 1.0:
            # source window of side S / scale centred on the patch centre, resized to S
            src = int(round(S / scale))
            h, w = s.size
            cy = y + P / 2 + self.rng.uniform(-P / 2, P / 2)
            cx = x + P / 2 + self.rng.uniform(-P / 2, P / 2)
            y0 = int(np.clip(round(cy - src / 2), 0, max(h - src, 0)))
            x0 = int(np.clip(round(cx - src / 2), 0, max(w - src, 0)))
            src_y, src_x = min(src, h), min(src, w)
            views = np.asarray(s.views[:, :, y0 : y0 + src_y, x0 : x0 + src_x])
            disp = s.disparity[y0 : y0 + src_y, x0 : x0 + src_x]
            mask = None if s.mask is None else s.mask[y0 : y0 + src_y, x0 : x0 + src_x]
            if src_y != src_x:  # scene smaller than the window: fall back to no scaling
                scale = 1.0
            else:
                views, disp, mask = aug.rescale(views, disp, (S, S), mask)
        if scale == 1.0:
            views = np.asarray(crop_with_context(s.views, y, x, P, c, axes=(2, 3)))
            disp = crop_with_context(s.disparity, y, x, P, c, axes=(0, 1))
            mask = None if s.mask is None else crop_with_context(s.mask, y, x, P, c, axes=(0, 1))
        if a.geometric:
            views, disp, mask = dihedral(views, disp, int(self.rng.integers(N_DIHEDRAL)), mask=mask)
        if a.negate and self.rng.random() < 0.5:
            views, disp = negate(views, disp)
        star = star_views_from_lf(views, n_views=d.n_views, interval=d.interval)  # (4, N, S, S, C)
        # Photometric changes are per view: applying them to the selected views equals applying them to
        # the whole light field and then selecting. Noise is added per batch (`batch`), drawn once per
        # distinct view: the centre view appears in all four directions and its copies stay identical.
        photo = aug.Photometric.draw(self.rng, a, star.shape[-1])
        self._last_noise = photo.noise
        clean = aug.Photometric(gains=photo.gains, gamma=photo.gamma, grey=photo.grey, noise=0.0)
        star = clean.apply(np.ascontiguousarray(star), self.rng)
        gt = np.ascontiguousarray(disp[c : c + P, c : c + P], np.float32)
        valid = np.isfinite(gt)
        if mask is not None:
            valid &= mask[c : c + P, c : c + P]
        gt = np.where(valid, gt, 0).astype(np.float32)
        return np.ascontiguousarray(np.moveaxis(star, -1, 2)), gt, valid

    def batch(self, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A batch: stars ``(B, 4, N, C, S, S)``, GT ``(B, P, P)``, masks ``(B, P, P)`` (noise included)."""
        xs, ys, ms, sig = [], [], [], []
        for _ in range(size):
            x, y, m = self.sample()
            xs.append(x), ys.append(y), ms.append(m), sig.append(self._last_noise)
        x = np.stack(xs)
        sig = np.asarray(sig, np.float32)
        if sig.max() > 0:
            gen = torch.Generator().manual_seed(int(self.rng.integers(2**62)))
            t = torch.from_numpy(x)
            noise = torch.randn(t.shape, generator=gen)
            mid = t.shape[2] // 2
            noise[:, 1:, mid] = noise[:, :1, mid]  # one draw for the centre view's four copies
            t.add_(noise.mul_(torch.from_numpy(sig)[:, None, None, None, None, None])).clamp_(0, 1)
        return x, np.stack(ys), np.stack(ms)


def stream_seed(*parts: int) -> int:
    """A 32-bit seed from integers (the same in every process: tuples of ints hash deterministically)."""
    return hash(tuple(int(p) for p in parts)) % 2**32


class WorkerBatches(torch.utils.data.IterableDataset):
    """Endless batches of one `PatchSampler` per DataLoader worker process: the worker memory-maps the
    cached scenes itself, so nothing large is sent to it."""

    def __init__(self, data_cfg, aug_cfg, batch_size: int, seed: int) -> None:
        super().__init__()
        self.data, self.aug, self.batch_size, self.seed = data_cfg, aug_cfg, batch_size, seed

    def __iter__(self):
        import warnings

        info = torch.utils.data.get_worker_info()
        torch.set_num_threads(1)
        with warnings.catch_warnings():  # the training process has said it once already
            warnings.simplefilter("ignore")
            scenes = load_scenes(dataclasses.replace(self.data, workers=0), progress=False)  # cached by now
        sampler = PatchSampler(scenes, self.data, self.aug, seed=stream_seed(self.seed, info.id if info else 0))
        while True:
            yield tuple(torch.from_numpy(a) for a in sampler.batch(self.batch_size))


def batch_stream(sampler: PatchSampler, data_cfg, aug_cfg, batch_size: int, *, seed: int, pin_memory: bool = False):
    """Training batches ``(x, y, mask)`` as CPU tensors, forever: from `sampler` in this process
    (``[data] workers = 0``), or from ``workers`` spawned DataLoader processes, each with its own
    sampler seeded by (`seed`, worker), batches handed over in shared memory."""
    if not data_cfg.workers:
        while True:
            yield tuple(torch.from_numpy(a) for a in sampler.batch(batch_size))
    import multiprocessing as mp

    loader = torch.utils.data.DataLoader(WorkerBatches(data_cfg, aug_cfg, batch_size, seed), batch_size=None,
                                         num_workers=data_cfg.workers, pin_memory=pin_memory, prefetch_factor=4,
                                         persistent_workers=True, multiprocessing_context=mp.get_context("spawn"))
    yield from loader
