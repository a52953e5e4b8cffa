"""Variants of `cnn3d2d-cv`'s searches on validation scenes, the network's estimate computed once per scene
and reused, so that each variant costs only its searches (docs/evaluation.md, "The sub-pixel fit and the
residual pass"). Prints per variant the means of MSE x100 / BadPix(0.07) / (0.03) / (0.01), no WMF.

    iimdepth synth val --scenes 4 --seed 7000 --size 256
    iimdepth synth val --scenes 2 --seed 7100 --size 256 --family specimen
    python scripts/hybrid_variants.py val --cache val_net \\
        --variants '{"today": {}, "p13": {"passes": [[0.3, 13]]}}' --fit parabola equiangular

Each variant is a dict of `NetworkCostVolume` keyword arguments; ``--fit`` swaps the sub-pixel fit of
every search (`iimdepth.classical.cost_volume.parabola_delta`) for each listed one in turn.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import iimdepth.classical.cost_volume as cost_volume
from iimdepth.hybrid import NetworkCostVolume
from iimdepth.io.hci import read_hci
from iimdepth.metrics import error_metrics

PARABOLA = cost_volume.parabola_delta


def equiangular(cm, c0, cp):
    """The V-shaped (equiangular line) fit through the costs at labels -1, 0, +1 (Shimizu and Okutomi 2001)."""
    den = np.maximum(cm - c0, cp - c0)
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(den > 1e-12, (cm - cp) / (2.0 * den), 0.0)
    return np.clip(delta, -0.5, 0.5)


FITS = {"parabola": PARABOLA, "equiangular": equiangular,
        "blend": lambda cm, c0, cp: 0.5 * (PARABOLA(cm, c0, cp) + equiangular(cm, c0, cp))}


class CachedNetwork:
    """Stands in for the network inside `NetworkCostVolume`: returns a stored estimate."""

    compute: dict = {}

    def __init__(self, d: np.ndarray) -> None:
        self.d = d

    def estimate(self, lf, *, interval=None):
        return self.d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", type=Path, help="folder of HCI-layout scenes with ground truth")
    ap.add_argument("--cache", type=Path, required=True, help="folder for the network's estimates (.npy)")
    ap.add_argument("--variants", default='{"today": {}}', help="JSON: name -> NetworkCostVolume kwargs")
    ap.add_argument("--fit", nargs="+", default=["parabola"], choices=sorted(FITS))
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    scenes = []
    for folder in sorted(p for p in args.scenes.iterdir() if p.is_dir()):
        lf = read_hci(folder)
        cached = args.cache / f"{folder.name}.npy"
        if not cached.exists():
            from iimdepth.models.inference import CNNMethod

            np.save(cached, CNNMethod().estimate(lf))
        scenes.append((lf, np.load(cached)))
    for fit in args.fit:
        cost_volume.parabola_delta = FITS[fit]
        for name, kwargs in json.loads(args.variants).items():
            rows = []
            for lf, d0 in scenes:
                e = error_metrics(NetworkCostVolume(net_method=CachedNetwork(d0), **kwargs).estimate(lf), lf.disparity)
                rows.append([e["mse_x100"], e["badpix_0.07"], e["badpix_0.03"], e["badpix_0.01"]])
            print(f"{fit:12s} {name:24s}", " ".join(f"{v:8.3f}" for v in np.mean(rows, axis=0)), flush=True)
    cost_volume.parabola_delta = PARABOLA


if __name__ == "__main__":
    main()
