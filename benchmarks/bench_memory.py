"""Peak memory of network inference on large view grids, against the bound that tiling promises.

Run ``PYTHONPATH=src python benchmarks/bench_memory.py`` (about 1-2 minutes on 2 idle cores at the
default sizes 512, 1024, 2048). For each size it builds a seeded random 9-view star (4 x 9 x 3 x S x S
float32: what `iimdepth.epi.star_tensor` hands the network) and runs `predict_star` (``--precision auto``:
bf16 where it is fast, fp32 elsewhere -- never bf16 on a CPU without fast bf16 kernels, where it is
emulated; the default tile of 512 px) on it, reporting:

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

from reference import (  # noqa: E402
    PeakMemory, add_reference_args, check_json_arg, format_reference, get_reference, positive_int, run_main, table,
    training_running, write_json,
)


def main(argv: list[str] | None = None) -> int:
    import torch

    from iimdepth.compute import compute_path, describe
    from iimdepth.models import build_model
    from iimdepth.models.inference import predict_star

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=positive_int, nargs="+", default=[512, 1024, 2048])
    p.add_argument("--tile", type=positive_int, default=512, help="predict_star tile (default 512, the default)")
    p.add_argument("--precision", default="auto", choices=["auto", "bf16", "fp32"],
                   help="default auto: bf16 only where it is fast (iimdepth.compute.bf16_fast)")
    p.add_argument("--max-gib", type=float, default=8.0, help="skip stars larger than this (GiB)")
    add_reference_args(p)
    args = p.parse_args(argv)
    check_json_arg(p, args)
    path = compute_path("cpu", args.precision)  # an InputError where bf16 does not run here
    ref = get_reference(args)
    print("## Reference figures of this machine\n")
    print(format_reference(ref) + "\n")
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
    print(f"## predict_star ({path['precision']}, tile {args.tile}) on random 9-view stars, cnn3d2d paper widths; "
          f"{describe(path)}\n")
    header = ["size", "star MiB (input)", "peak RSS +MiB", "peak RSS MiB", "time s", "note"]
    print(table(rows, header))
    if args.json:
        write_json(args.json, {"reference": ref, "compute": path, "tile": args.tile,
                               "rows": [dict(zip(header, r)) for r in rows]})
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
