"""Crops of raw captures side by side: the EIA and the white frame, a few lenses wide, at the sensor's
own pixels (to compare simulated captures with real ones by eye).

    PYTHONPATH=src python scripts/make_capset_figure.py docs/img/capset_eia.png \
        ../shared/data/lfm/antleg capset/fluorescent_009200_eia capset/specimen_009201_eia

Each column: the capture's EIA and its white frame, the same ``LENSES`` x ``LENSES`` lenses around the
lattice's middle lens (fitted on the white frame), each scaled to its own 0.5-99.5th percentiles.
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from iimdepth.iim.grid import estimate_lattice  # noqa: E402
from iimdepth.io.capture import read_capture  # noqa: E402

LENSES = 5


def _crop(frame: np.ndarray, lattice) -> np.ndarray:
    grey = frame if frame.ndim == 2 else frame.mean(axis=-1)
    rows, cols = lattice.n_lenses
    x, y = lattice.centres()[rows // 2, cols // 2]
    half = 0.5 * LENSES * lattice.pitch
    crop = grey[int(y - half):int(y + half), int(x - half):int(x + half)].astype(np.float32)
    lo, hi = np.percentile(crop, [0.5, 99.5])
    return np.clip((crop - lo) / max(hi - lo, 1e-12), 0, 1)


def main(target: Path, captures: list[Path]) -> None:
    fig, axes = plt.subplots(2, len(captures), figsize=(2.6 * len(captures), 5.4), squeeze=False)
    for j, path in enumerate(captures):
        cap = read_capture(path)
        lattice = estimate_lattice(cap.white)
        name = path.name.removesuffix("_eia")
        for i, (frame, what) in enumerate(((cap.eia, "EIA"), (cap.white, "white frame"))):
            ax = axes[i, j]
            ax.imshow(_crop(frame, lattice), cmap="gray", interpolation="nearest")
            ax.set_title(f"{name}: {what}\npitch {lattice.pitch:.2f} px" if i == 0 else what, fontsize=8)
            ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(target, dpi=90)
    print(f"wrote {target}")


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), [Path(a) for a in sys.argv[2:]])
