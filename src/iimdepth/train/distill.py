"""Knowledge distillation: a teacher network's disparity maps as the training targets.

With ``[data] teacher = "<weights>.safetensors"`` every training scene's target becomes the teacher's
whole-image prediction (fp32, the reference path) instead of its ground truth, so a slimmer student
learns to reproduce the teacher (Hinton et al. 2015; here on a regression output, the teacher's map).
Scenes without ground truth (the star-only HCI folders) are then usable training data. The maps are
computed once per scene and cached in ``<cache>/teacher-<hash of the weights file>/<scene>.npy``.

A source's ``targets = "<method>"`` (`with_method_targets`) does the same for one hci source with any
depth method that gives a confidence, keeping only its most confident pixels: pseudo-labels from an
estimator more precise than the network being trained (self-training, Lee 2013; Xie et al. 2020).

The student sees the teacher's map of the *unaugmented* scene: the sampler transforms it with the
views (rotations, rescaling) as it does the ground truth, and photometric changes leave it as it is,
so the student learns the teacher's answer without its sensitivity to brightness or noise.

References
----------
.. [1] Hinton, Vinyals, Dean, "Distilling the Knowledge in a Neural Network", NIPS Deep Learning
   Workshop 2014 (arXiv:1503.02531).
.. [2] Lee, "Pseudo-Label: The Simple and Efficient Semi-Supervised Learning Method for Deep Neural
   Networks", ICML Workshop on Challenges in Representation Learning 2013.
.. [3] Xie, Luong, Hovy, Le, "Self-training with Noisy Student improves ImageNet classification", CVPR 2020.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from iimdepth.errors import InputError
from iimdepth.train.cache import load_cached_array


def weights_hash(path: str | os.PathLike) -> str:
    """A short hash of a weights file's bytes (names its cache folder: new weights, new targets)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:10]


def teacher_map(model, views: np.ndarray, *, interval: int) -> np.ndarray:
    """The teacher's disparity ``(H, W)`` (px per view step, as the ground truth) of a scene's views
    ``(V, U, H, W, C)`` (uint8 or float in 0..1): `CNNMethod.estimate` (the teacher's own star) on the fp32
    reference path."""
    from iimdepth.lightfield import LightField
    from iimdepth.models.inference import CNNMethod

    scale = 255.0 if views.dtype == np.uint8 else 1.0
    lf = LightField(np.asarray(views, np.float32) / np.float32(scale))
    return CNNMethod(name=None, model=model, precision="fp32", device="cpu").estimate(lf, interval=interval)


def with_teacher_targets(scenes: list, teacher: str | os.PathLike, *, cache: str | os.PathLike, interval: int,
                         progress: bool = True) -> list:
    """`scenes` with the teacher's maps as their disparity (every pixel counts: no mask)."""
    from tqdm import tqdm

    from iimdepth.io.atomic import atomic_path
    from iimdepth.models.inference import load_weights

    teacher = Path(teacher)
    if not teacher.is_file():
        raise InputError(f"{teacher}: [data] teacher weights not found")
    folder = Path(cache) / f"teacher-{teacher.stem}-{weights_hash(teacher)}"
    folder.mkdir(parents=True, exist_ok=True)
    model = None
    out = []
    for s in tqdm(scenes, desc="teacher targets", unit="scene", disable=not progress, leave=False):
        path = folder / f"{s.name}.npy"
        if not path.exists():
            if model is None:
                model = load_weights(teacher)
            d = teacher_map(model, s.views, interval=interval)
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as f:
                    np.save(f, d.astype(np.float32))
        d = load_cached_array(path)
        if d.shape != s.size:
            raise InputError(f"{path}: teacher map {d.shape} does not fit scene {s.name} {s.size}; delete it")
        out.append(dataclasses.replace(s, disparity=d, mask=None))
    return out


def method_targets_key(method: str, options: dict) -> str:
    """The cache folder name of a method's pseudo-labels: the method, its options and the bytes of the
    network weights it reads, if any (new weights or options, new labels)."""
    from iimdepth import methods
    from iimdepth.models.inference import choose_weights

    net = ""
    if methods.accepts(method, "weights"):
        path, _ = choose_weights(options.get("weights"), options.get("device", "cpu"))
        net = weights_hash(path) if Path(path).is_file() else str(path)
    text = json.dumps({"method": method, "options": options, "weights": net}, sort_keys=True)
    return f"pseudo-{method}-{hashlib.sha256(text.encode()).hexdigest()[:10]}"


def with_method_targets(scene, path: str | os.PathLike, method: str, options: dict, *, keep: float,
                        cache: str | os.PathLike):
    """`scene` (an hci folder read without GT) with a depth method's estimate of the folder at `path` as its
    target, counted only on the `keep` fraction of pixels of highest confidence (pseudo-labelling: a
    precise but slow estimator, e.g. ``cnn3d2d-cv`` with test-time augmentation, teaches the network on
    real-domain scenes that have no ground truth; its least confident pixels, mostly occlusion edges, are
    left out). Estimate and confidence are computed once and cached in ``<cache>/<method_targets_key>/``."""
    from iimdepth import methods
    from iimdepth.io.atomic import atomic_path
    from iimdepth.io.hci import read_hci

    folder = Path(cache) / method_targets_key(method, options)
    folder.mkdir(parents=True, exist_ok=True)
    d_path, c_path = folder / f"{scene.name}.npy", folder / f"{scene.name}.confidence.npy"
    if not (d_path.exists() and c_path.exists()):
        m = methods.get_method(method, **options)
        d, conf = methods.estimate(m, read_hci(path))
        if conf is None:
            raise InputError(f"method {method!r} gives no confidence: it cannot make pseudo-labels (targets)")
        for p, a in ((c_path, conf), (d_path, d)):  # the map last: its presence means both are whole
            with atomic_path(p) as tmp:
                with open(tmp, "wb") as f:
                    np.save(f, np.asarray(a, np.float32))
    d, conf = load_cached_array(d_path), load_cached_array(c_path)
    for p, a in ((d_path, d), (c_path, conf)):
        if a.shape != scene.size:
            raise InputError(f"{p}: cached {a.shape} does not fit scene {scene.name} {scene.size}; delete it")
    ok = np.isfinite(d) & np.isfinite(conf)
    if not ok.any():
        raise InputError(f"{d_path}: no finite pseudo-label; delete it")
    mask = ok.copy()
    if keep < 1:
        mask &= conf >= np.quantile(conf[ok], 1.0 - keep)
    return dataclasses.replace(scene, disparity=np.where(ok, d, np.nan).astype(np.float32), mask=mask)
