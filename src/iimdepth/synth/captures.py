"""Simulated integral-imaging captures with the traits of real ones, and their exact ground truth.

`draw_traits` draws, from a seed, what a real microscope capture varies in (`REAL_TRAITS`: lens pitch,
usable views, view size, lattice rotation and offset, the lens image, vignetting, a white frame that
does not quite match, low light and shot noise, the lens's blur); `simulate_real_capture` renders a
scene of the synthetic families (`iimdepth.synth.generate`: ``"fluorescent"``, translucent
structures over a dark background, or ``"specimen"``, opaque reliefs) with one rendered view per
decoded view and passes it through the forward model `iimdepth.iim.simulate.simulate_capture`.

Ground truth. The decoder samples ``n = floor(pitch)`` views per lens at the lattice offsets
``(k - (n - 1) / 2) / n`` of a pitch, exactly where the forward model puts rendered view k of an
``n x n`` grid, and view pixel (y, x) is lens (y, x), i.e. rendered pixel (y, x). So the decoded
centre view is the rendered centre view (n is odd), a view step of the decoded grid is one rendered
view step, and the scene's GT disparity is the GT of the decoded centre view, in the package's
convention (px per view step, HCI sign). What the decoder's resampling (rotated, non-integer
lattice) and the lens's blur add is a symmetric blur, which moves no point. It rides with the
capture (`iimdepth.io.capture.Capture.disparity`, ``gt_disp_lowres.pfm`` of the capture folder).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from iimdepth.errors import InputError

#: The ranges `draw_traits` draws from (uniform unless said). Pitch: ``n + U(0.05, 0.95)`` px with the
#: views per lens ``n`` odd in 15..27 (so the pitch spans 15-28 px; odd: the decoded grid has a centre
#: view); usable views ``m`` odd in 9..17 and at most ``n / sqrt(2)`` (what a round lens image inside
#: a square cell leaves); antleg: pitch 27.55 px, 27 views per lens, 17 usable, 93 x 77 px views,
#: 0.245 degrees.
REAL_TRAITS: dict[str, tuple[float, float]] = {
    "views_per_lens": (15, 27),
    "usable_views": (9, 17),
    "view_size_px": (70, 130),
    "rotation_deg": (-1.0, 1.0),
    "offset_px": (0.0, 1.0),
    "aperture_edge": (0.05, 0.16),
    "vignetting": (0.1, 0.4),
    "field_vignetting": (0.05, 0.3),
    "psf_sigma_px": (0.4, 1.2),
    "flat_residual": (0.005, 0.03),
    "exposure": (0.08, 0.3),
    "white_exposure": (0.6, 0.85),
    "full_well_e": (8000.0, 30000.0),
    "read_noise_e": (1.5, 6.0),
    "dark_level": (0.01, 0.05),
    "disparity_min": (-1.0, -0.3),
    "disparity_max": (0.2, 0.9),
}

#: Families a capture may show: translucent fluorescent structures, or opaque reliefs on a slide.
CAPTURE_FAMILIES = ("fluorescent", "specimen")


@dataclass(frozen=True)
class CaptureTraits:
    """One capture's drawn traits (`draw_traits`); ``simulate`` holds `simulate_capture`'s options."""

    seed: int
    family: str
    size: tuple[int, int]  # (H, W) of the views = lenses
    views_per_lens: int
    usable_views: int
    disparity_range: tuple[float, float]
    simulate: dict

    def to_dict(self) -> dict:
        return asdict(self)


def _odd_between(rng, lo: int, hi: int) -> int:
    choices = list(range(lo + (lo + 1) % 2, hi + 1, 2))
    return int(rng.choice(choices))


def draw_traits(seed: int, family: str | None = None) -> CaptureTraits:
    """The traits of simulated capture `seed` (deterministic: its own random stream), drawn from
    `REAL_TRAITS`; `family` None: ``"fluorescent"`` for even seeds, ``"specimen"`` for odd ones."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    if family is None:
        family = CAPTURE_FAMILIES[int(seed) % 2]
    from iimdepth.synth import FAMILIES

    if family not in FAMILIES:
        raise InputError(f"family must be one of {', '.join(FAMILIES)}, got {family!r}")
    t = REAL_TRAITS
    rng = np.random.default_rng([int(seed), 0xCA97])

    def u(key):
        return float(rng.uniform(*t[key]))

    n = _odd_between(rng, *(int(v) for v in t["views_per_lens"]))
    m_hi = min(int(t["usable_views"][1]), int(math.floor(n / math.sqrt(2))))
    m = _odd_between(rng, int(t["usable_views"][0]), m_hi)
    lo, hi = (int(v) for v in t["view_size_px"])
    size = (int(rng.integers(lo, hi + 1)), int(rng.integers(lo, hi + 1)))
    pitch = (n + float(rng.uniform(0.05, 0.95)), n + float(rng.uniform(0.05, 0.95)))
    sim = {
        "pitch": pitch,
        "rotation_deg": u("rotation_deg"),
        "offset": (u("offset_px"), u("offset_px")),
        # the lens image's edge midway between the corner views of the m x m and (m + 2) x (m + 2) squares
        "aperture": math.sqrt(2.0) * m / n,
        "vignetting": u("vignetting"),
        "field_vignetting": u("field_vignetting"),
        "psf_sigma": u("psf_sigma_px"),
        "flat_residual": u("flat_residual"),
        "exposure": u("exposure"),
        "white_exposure": u("white_exposure"),
        "shot_noise": u("full_well_e"),
        "read_noise": u("read_noise_e"),
        "dark_level": u("dark_level"),
        "aperture_edge": u("aperture_edge"),  # drawn last: the draws above stay those of earlier versions
        "bits": 16,
        "seed": int(seed),
    }
    d_range = (round(u("disparity_min"), 3), round(u("disparity_max"), 3))
    return CaptureTraits(seed=int(seed), family=family, size=size, views_per_lens=n, usable_views=m,
                         disparity_range=d_range, simulate=sim)


def simulate_real_capture(traits: CaptureTraits, *, progress: bool = False):
    """(capture with its ground truth, the rendered grey light field) for `traits`.

    The scene is rendered noise-free with ``views_per_lens`` x ``views_per_lens`` views (the sensor adds
    the noise) and made grey (fluorescence and most microscope cameras are monochrome)."""
    from dataclasses import replace

    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.lightfield import LightField
    from iimdepth.synth import generate

    lf = generate(traits.seed, size=traits.size, views=traits.views_per_lens,
                  disparity_range=traits.disparity_range, family=traits.family, noise_sigma=0.0, supersample=2,
                  progress=progress)
    grey = LightField(np.ascontiguousarray(lf.views.mean(axis=-1, keepdims=True), np.float32),
                      disparity=lf.disparity, depth=lf.depth, meta=lf.meta)
    cap = simulate_capture(grey, **traits.simulate)
    meta = dict(cap.meta)
    meta["traits"] = traits.to_dict()
    meta["synth"] = {"scene": lf.meta["scene"], "params": lf.meta["params"]}
    return replace(cap, meta=meta, disparity=lf.disparity), grey
