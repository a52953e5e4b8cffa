"""Where a simulated capture's ground truth stands under the held-out-view score (docs/evaluation.md).

For one `iimdepth synth --preset real-traits` seed, simulates the capture as drawn and with its traits
switched off one group at a time, decodes each as `iimdepth run` does, and prints the held-out MAE of
the cost volume's map, of the GT, of the GT scaled by 0.9-1.1 (where the score's optimum lies), and the two maps'
scores split by the GT's gradient (depth edges against smooth parts). Used to find out why the GT of
opaque specimens scores worse than the cost volume (issue 19, item 3's antleg rule).

    python scripts/heldout_bias.py 9203
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from iimdepth.consistency import heldout_consistency
from iimdepth.evaluate import _CapturePath
from iimdepth.io.capture import write_capture
from iimdepth.methods import views_read
from iimdepth.metrics import HCI_BORDER, evaluation_mask
from iimdepth.synth.captures import draw_traits, simulate_real_capture

VARIANTS = {
    "as drawn": {},
    "no flat-field residual, no vignetting": {"flat_residual": 0.0, "vignetting": 0.0, "field_vignetting": 0.0},
    "no lens PSF": {"psf_sigma": 0.0},
    "no noise": {"shot_noise": None, "read_noise": 0.0},
    "all four off": {"flat_residual": 0.0, "vignetting": 0.0, "field_vignetting": 0.0, "psf_sigma": 0.0,
                     "shot_noise": None, "read_noise": 0.0},
}
EDGE = 0.1  # px of disparity per px: the GT's depth edges


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seed", type=int)
    args = ap.parse_args()
    traits = draw_traits(args.seed)
    path = _CapturePath(["cost-volume"], None, None, {})
    method = path.methods(["cost-volume"])[0]
    print(f"seed {args.seed}: {traits.family}, {traits.views_per_lens} views per lens, views {traits.size}")
    print("| variant | cost volume | GT | best GT scale (score) | mean abs(cv - GT) px | "
          f"edges (abs grad GT > {EDGE}): share, cv / GT | elsewhere: cv / GT |")
    print("|---|---:|---:|---|---:|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, change in VARIANTS.items():
            cap, _ = simulate_real_capture(dataclasses.replace(traits, simulate={**traits.simulate, **change}))
            folder = write_capture(cap, Path(tmp) / f"v{len(name)}", overwrite=True)
            lf = path.load(folder)
            gt = lf.disparity
            d, *_ = path.estimate(method, lf, str(folder))
            mask = evaluation_mask(gt.shape, border=HCI_BORDER)
            signal = path.signal(lf)
            if signal is not None:
                mask &= signal
            read = views_read(method, lf)

            def score(m, keep_map=False):
                return heldout_consistency(lf, m, read, mask=mask, keep_map=keep_map)

            scales = {s: score(gt * s).heldout_views_mae for s in (0.9, 0.95, 1.0, 1.05, 1.1)}
            best = min(scales, key=scales.get)
            a, b = score(d, True), score(gt, True)
            ok = np.isfinite(a.map) & np.isfinite(b.map) & np.isfinite(gt)
            edge = ok & (np.nan_to_num(np.hypot(*np.gradient(gt))) > EDGE)
            rest = ok & ~edge
            print(f"| {name} | {a.heldout_views_mae:.5f} | {b.heldout_views_mae:.5f} | {best} "
                  f"({scales[best]:.5f}) | {np.nanmean(np.abs(d - gt)[mask]):.4f} | {edge.sum() / ok.sum():.1%}, "
                  f"{a.map[edge].mean():.4f} / {b.map[edge].mean():.4f} | "
                  f"{a.map[rest].mean():.4f} / {b.map[rest].mean():.4f} |", flush=True)


if __name__ == "__main__":
    main()
