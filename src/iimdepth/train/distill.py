"""Knowledge distillation: a teacher network's disparity maps as the training targets.

With ``[data] teacher = "<weights>.safetensors"`` every training scene's target becomes the teacher's
whole-image prediction (fp32, the reference path) instead of its ground truth, so a slimmer student
learns to reproduce the teacher (Hinton et al. 2015; here on a regression output, the teacher's map).
Scenes without ground truth (the star-only HCI folders) are then usable training data. The maps are
computed once per scene and cached in ``<cache>/teacher-<hash of the weights file>/<scene>.npy``.

The student sees the teacher's map of the *unaugmented* scene: the sampler transforms it with the
views (rotations, rescaling) as it does the ground truth, and photometric changes leave it as it is,
so the student learns the teacher's answer without its sensitivity to brightness or noise.

References
----------
.. [1] Hinton, Vinyals, Dean, "Distilling the Knowledge in a Neural Network", NIPS Deep Learning
   Workshop 2014 (arXiv:1503.02531).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path

import numpy as np

from iimdepth.errors import InputError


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
        d = np.load(path)
        if d.shape != s.size:
            raise InputError(f"{path}: teacher map {d.shape} does not fit scene {s.name} {s.size}; delete it")
        out.append(dataclasses.replace(s, disparity=d, mask=None))
    return out
