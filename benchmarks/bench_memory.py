"""Peak memory of network inference on large view grids, against the bound that tiling promises.

Run ``PYTHONPATH=src python benchmarks/bench_memory.py`` (about 1-2 minutes on 2 idle cores at the
default sizes 512, 1024, 2048). For each size it builds a seeded random 9-view star (4 x 9 x 3 x S x S
float32: what `iimdepth.epi.star_tensor` hands the network) and runs `predict_star` (bf16, the default
tile of 512 px) on it, reporting:

* the star's own size (input, already resident before the measurement);
* the peak resident-set growth during `predict_star` (VmHWM, reset before each run) and the time;
* the bound: one tile's working set, measured at 512 px, plus the output map -- tiling keeps the peak
  independent of the image size, so the 2048 x 2048 row must stay under the bound measured at 512.

The network has the paper's widths and a seeded random initialisation (memory and speed do not depend on
the weights). A size whose star does not fit in memory comfortably (``--max-gib``) is skipped.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from reference import PeakMemory, table, training_running  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    import torch

    from iimdepth.models import build_model
    from iimdepth.models.inference import predict_star

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[512, 1024, 2048])
    p.add_argument("--tile", type=int, default=512, help="predict_star tile (default 512, the default)")
    p.add_argument("--precision", default="bf16", choices=["bf16", "fp32", "auto"])
    p.add_argument("--max-gib", type=float, default=8.0, help="skip stars larger than this (GiB)")
    args = p.parse_args(argv)
    if training_running():
        print("** WARNING: an 'iimdepth train' process is running; times are not representative "
              "(memory figures are) **\n")

    torch.manual_seed(0)
    net = build_model("cnn3d2d").eval()
    rows, tile_peak = [], None
    for s in sorted(args.sizes):
        nbytes = 4 * 9 * 3 * s * s * 4
        if nbytes / 2**30 > args.max_gib:
            rows.append([f"{s}x{s}", nbytes / 2**20, float("nan"), float("nan"), float("nan"), "skipped (--max-gib)"])
            continue
        star = np.random.default_rng(s).random((4, 9, 3, s, s), dtype=np.float32)
        with PeakMemory(trace=False) as pm:
            t0 = time.perf_counter()
            out = predict_star(net, star, tile=args.tile, precision=args.precision)
            dt = time.perf_counter() - t0
        assert out.shape == (s, s) and np.isfinite(out).all()
        if s <= args.tile and tile_peak is None:
            tile_peak = pm.rss_delta_mib
        note = "one tile" if s <= args.tile else f"{int(np.ceil(s / args.tile)) ** 2} tiles"
        if tile_peak is not None and s > args.tile:
            bound = tile_peak + s * s * 4 / 2**20  # one tile's working set + the output map
            note += f"; bound {bound:.0f} MiB: {'within' if pm.rss_delta_mib <= bound else 'EXCEEDED'}"
        rows.append([f"{s}x{s}", nbytes / 2**20, pm.rss_delta_mib, pm.rss_mib, dt, note])
        del star, out
    print(f"## predict_star ({args.precision}, tile {args.tile}) on random 9-view stars, cnn3d2d paper widths, "
          f"torch threads {torch.get_num_threads()}\n")
    print(table(rows, ["size", "star MiB (input)", "peak RSS +MiB", "peak RSS MiB", "time s", "note"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
