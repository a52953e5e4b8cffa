"""``refined-cv``: the star cost volume's estimate, corrected by a small learned refiner (beyond the paper).

The plain cost volume (`iimdepth.classical.cost_volume.StarCostVolume`) is precise where its cost curve
has one clear minimum and wrong where noise, weak texture or a translucent layer give it several; what
tells the two apart is local: the shape of the cost curves of the neighbourhood, the texture of the
centre view and the structure of the map around the pixel. A small 2D network reads exactly that and
picks the disparity, so it can be trained in minutes on a CPU (issue 21's "learned refinement";
on microscope captures it is issue 19's learned path):

1. ``base`` = the star cost volume's winner-takes-all map (the ``cost-volume`` method, same options),
   or the map of the method the weights were trained on (``training.base`` in their JSON);
2. a *residual* volume around it, ``base + offsets`` with `OFFSETS` (+-0.6 px, 0.1 px apart), from
   `StarCostVolume.cost_volume(base=...)`;
3. `features`: per pixel the residual costs relative to their minimum, the minimum itself, ``base``
   minus its Gaussian blur (local structure, not the absolute disparity) and the centre view's
   luminance (z-scored): every channel is a scalar field, so rotations and flips are valid
   augmentations and the refiner does not depend on the scene's disparity range;
4. `RefinerNet`: dilated 3x3 convolutions (receptive field 37 px) -> a logit per offset, added to
   ``-beta`` times the relative cost (at initialisation: the soft minimum of the cost curve) -> the
   softmax-weighted mean offset, with ``gate`` times a learned share in 0..1 (so that it can keep a
   base that is already right to better than the 0.1 px between offsets); the result is
   ``base + offset``.

About 54 k multiply-adds per pixel (14 GMAC for a 512x512 map, ~0.3 s on two AVX2 cores): the cost
volume is most of the time. Weights: ``models/weights/refiner_capture.safetensors`` (trained on
simulated IIM captures with real capture traits; docs/model_card_refiner.md).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField

#: Residual offsets (px per view step) searched around the cost volume's estimate.
OFFSETS = tuple(float(v) for v in np.round(np.linspace(-0.6, 0.6, 13), 6))
#: Scale of the structure channel's blur (px).
STRUCTURE_SIGMA = 2.0
#: Channels `features` makes for ``k`` offsets: k relative costs, the minimum cost, structure, luminance.
EXTRA_CHANNELS = 3
#: The shipped refiner of microscope captures.
CAPTURE_WEIGHTS = Path(__file__).resolve().parent / "weights" / "refiner_capture.safetensors"
#: Names that ``weights=`` accepts besides a file path.
NAMED_WEIGHTS = {"capture": CAPTURE_WEIGHTS}


def features(cost: np.ndarray, base: np.ndarray, grey: np.ndarray, truncation: float) -> np.ndarray:
    """``(k + 3, H, W)`` float32 refiner input from the residual volume `cost` (k, H, W) around `base`
    (H, W) and the centre view's luminance `grey` (H, W) (module doc, step 3)."""
    import cv2

    if cost.ndim != 3 or cost.shape[1:] != base.shape or grey.shape != base.shape:
        raise InputError(f"refiner features: cost {cost.shape}, base {base.shape} and grey {grey.shape} disagree")
    tau = np.float32(truncation)
    cmin = cost.min(axis=0)
    rel = (cost - cmin[None]) / tau
    b = base.astype(np.float32)
    structure = np.clip(b - cv2.GaussianBlur(b, (0, 0), STRUCTURE_SIGMA, borderType=cv2.BORDER_REPLICATE), -2, 2)
    g = grey.astype(np.float32)
    lum = np.clip((g - g.mean()) / (g.std() + 1e-3), -5, 5)
    return np.concatenate([rel, (cmin / tau)[None], structure[None], lum[None]]).astype(np.float32)


def base_and_features(cv, lf: LightField, offsets, *, interval: int | None = None, base_method: Any = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``(base (H, W), features (k + 3, H, W))`` of `lf`: steps 1-3 of the module doc with the cost volume
    `cv` (a `StarCostVolume`) and the residual `offsets`; the method and its training both call this.
    `base_method` (a `DepthMethod`) gives the first estimate instead of `cv`'s own."""
    from iimdepth.classical import grey

    base = (cv if base_method is None else base_method).estimate(lf, interval=interval)
    base = np.asarray(base, np.float32)
    cost = cv.cost_volume(lf, interval=interval, base=base, labels=np.asarray(offsets, np.float64))
    return base, features(cost, base, grey(lf.centre_view), cv.truncation)


class RefinerNet(nn.Module):
    """Dilated 3x3 convolutions over `features` -> per-offset logits -> soft-argmin offset (module doc).

    ``forward(x)`` with x ``(B, k + 3, H, W)`` returns ``(offset (B, H, W), probabilities (B, k, H, W))``.
    """

    registry_name = "refiner"

    def __init__(self, *, offsets=OFFSETS, width: int = 32, dilations=(1, 2, 4, 8, 1), gate: bool = False) -> None:
        super().__init__()
        offsets = tuple(float(v) for v in offsets)
        if len(offsets) < 3 or any(b <= a for a, b in zip(offsets, offsets[1:])):
            raise InputError(f"refiner: offsets must be >= 3 increasing values, got {offsets!r}")
        if not isinstance(width, int) or width < 4:
            raise InputError(f"refiner: width must be an integer >= 4, got {width!r}")
        if not all(isinstance(d, int) and d >= 1 for d in dilations):
            raise InputError(f"refiner: dilations must be positive integers, got {dilations!r}")
        if not isinstance(gate, bool):
            raise InputError(f"refiner: gate must be true or false, got {gate!r}")
        self.options = {"offsets": list(offsets), "width": width, "dilations": list(dilations), "gate": gate}
        k = len(offsets)
        self.register_buffer("offsets", torch.tensor(offsets, dtype=torch.float32), persistent=False)
        layers: list[nn.Module] = [nn.Conv2d(k + EXTRA_CHANNELS, width, 3, padding=1, padding_mode="replicate"),
                                   nn.ReLU(inplace=True)]
        for d in dilations:
            layers += [nn.Conv2d(width, width, 3, padding=d, dilation=d, padding_mode="replicate"),
                       nn.ReLU(inplace=True)]
        layers.append(nn.Conv2d(width, k + int(gate), 3, padding=1, padding_mode="replicate"))
        self.body = nn.Sequential(*layers)
        nn.init.zeros_(self.body[-1].weight)  # start as the soft minimum of the cost curve
        nn.init.zeros_(self.body[-1].bias)
        if gate:  # the share of the offset applied: starts near 1, learns to keep a base that is right
            with torch.no_grad():
                self.body[-1].bias[k] = 3.0
        # sharpness of that soft minimum: relative costs are in truncation units (0..1)
        self.log_beta = nn.Parameter(torch.tensor(float(np.log(20.0))))

    @property
    def margin(self) -> int:
        """Pixels of context each output pixel reads on each side."""
        return 2 + sum(self.options["dilations"])

    def forward(self, x):
        k = self.offsets.numel()
        out = self.body(x)
        logits = out[:, :k] - self.log_beta.exp() * x[:, :k]
        p = torch.softmax(logits, dim=1)
        offset = (p * self.offsets.view(1, k, 1, 1)).sum(dim=1)
        if self.options["gate"]:
            offset = offset * torch.sigmoid(out[:, k])
        return offset, p


def build_refiner(**options: Any):
    """A fresh `RefinerNet` with `options` (`InputError` for bad ones)."""
    try:
        return RefinerNet(**options)
    except TypeError as exc:
        raise InputError(f"refiner: bad options {sorted(options)} ({exc})") from None


def load_refiner(path: str | os.PathLike):
    """The `RefinerNet` stored at `path` (safetensors + JSON, as `iimdepth.models.inference.save_weights`
    writes them), in eval mode on the CPU (it is fed CPU tensors); `InputError` for a missing, corrupt
    or mismatched file, or weights of another model."""
    from iimdepth.models.inference import load_stored_model

    def build(info: dict):
        if info.get("model") != "refiner":
            raise InputError(f"{path}: these weights are for model {info.get('model')!r}, not the refiner")
        return build_refiner(**info.get("options", {}))

    return load_stored_model(path, build, what="refiner weights")


def run_refiner(net, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(offset (H, W), probabilities (k, H, W))`` of `net` on one feature map (fp32, CPU)."""
    with torch.inference_mode():
        off, p = net(torch.from_numpy(np.ascontiguousarray(feats))[None])
    return off[0].numpy().astype(np.float32), p[0].numpy()


class RefinedCostVolume:
    """A `DepthMethod`: the star cost volume, then the learned refiner (module doc).

    Parameters
    ----------
    weights : "capture" or path, optional
        The refiner's ``.safetensors``: a shipped one by name (`NAMED_WEIGHTS`; default "capture", the
        refiner of microscope captures, the only one shipped) or a file. The weights record the method whose estimates they
        were trained to correct (``training.base`` in their JSON, default ``cost-volume``): that
        method gives the first estimate (a refiner learns its base's errors).
    n_views, disparity_range, n_labels, truncation, radius, eps, occlusion_aware, arm_radius
        Options of the base `StarCostVolume` (the ``cost-volume`` method's; its residual volume uses
        the same).
    """

    name = "refined-cv"

    def __init__(self, *, weights: str | os.PathLike | None = None, n_views: int = 9,
                 disparity_range: tuple[float, float] = (-3.5, 3.5), n_labels: int = 71, truncation: float = 0.1,
                 radius: int = 4, eps: float = 1e-4, occlusion_aware: bool = True, arm_radius: int = 3) -> None:
        from iimdepth.classical.cost_volume import StarCostVolume

        # explicit options (not **kwargs): `iimdepth.methods.accepts` reads them from the signature
        self.cv = StarCostVolume(n_views=n_views, disparity_range=disparity_range, n_labels=n_labels,
                                 truncation=truncation, radius=radius, eps=eps, occlusion_aware=occlusion_aware,
                                 arm_radius=arm_radius)
        named = weights is None or (isinstance(weights, str) and weights in NAMED_WEIGHTS)
        self.weights = NAMED_WEIGHTS[weights or "capture"] if named else Path(weights)
        self.weights_choice = f"the shipped {weights or 'capture'} refiner" if named else "weights file"
        self.net = load_refiner(self.weights)
        self.offsets = np.asarray(self.net.options["offsets"], np.float64)
        self.n_views = self.cv.n_views
        self.base = (self.net.weights_info.get("training") or {}).get("base", "cost-volume")
        self.base_method = None
        if self.base != "cost-volume":
            from iimdepth.methods import get_method

            self.base_method = get_method(self.base)

    @property
    def disparity_range(self) -> tuple[float, float]:
        """The range its base cost volume searches (the refiner moves the estimate by at most the largest
        offset beyond it): read by `run`'s warnings on ground truth or estimates at the range's ends."""
        return self.cv.disparity_range

    @property
    def compute(self) -> dict:
        """Where the refiner runs (`iimdepth.compute.compute_path`) and its weights."""
        from iimdepth.compute import compute_path

        return {**compute_path("cpu", "fp32"), "weights": {"file": self.weights.name, "model": "refiner",
                                                           "width": float(self.net.options["width"]),
                                                           "choice": self.weights_choice}}

    def estimate(self, lf: LightField, *, interval: int | None = None) -> np.ndarray:
        """Centre-view disparity (H, W) float32, pixels per step of ``lf``'s view grid."""
        return self.estimate_with_confidence(lf, interval=interval)[0]

    def estimate_with_confidence(self, lf: LightField, *, interval: int | None = None):
        """``(disparity, confidence)``: the confidence is the refiner's probability within 0.15 px of its
        answer times the map's local smoothness (`iimdepth.confidence.smoothness`)."""
        from iimdepth.confidence import smoothness

        base, feats = base_and_features(self.cv, lf, self.offsets, interval=interval, base_method=self.base_method)
        off, p = run_refiner(self.net, feats)
        near = np.abs(self.offsets[:, None, None] - off[None]) <= 0.15 + 1e-6
        mass = np.where(near, p, 0).sum(axis=0)
        d = (base + off).astype(np.float32)
        return d, np.clip(mass * smoothness(d), 0, 1).astype(np.float32)
