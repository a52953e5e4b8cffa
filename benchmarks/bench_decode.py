"""Decode speed and peak memory on the paper's EIA size: 4028 x 4028 px, 76 x 76 lenses of 53 px.

Run: ``PYTHONPATH=src python benchmarks/bench_decode.py [--size 4028] [--pitch 53] [--repeat 3]``.
Prints the machine's reference figures (`reference.py`, ``--reference FILE`` to reuse saved ones), then a
table: wall time (best of `repeat`, after one untimed decode of a small capture that loads numba's
compiled kernel), peak extra memory (tracemalloc: numpy reports its buffers) relative to the float32
EIA, and the time one copy of the EIA takes at the reference copy bandwidth (array bytes per second, as
`reference.py` counts it) for scale.
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference import (  # noqa: E402  (also puts src/ on the path)
    add_reference_args, check_json_arg, format_reference, get_reference, positive_int, run_main, write_json,
)

from iimdepth.iim.decode import decode  # noqa: E402
from iimdepth.iim.grid import Lattice, estimate_lattice  # noqa: E402
from iimdepth.io.capture import Capture  # noqa: E402


def make_capture(size: int, pitch: int, seed: int = 0) -> tuple[Capture, Lattice]:
    """A 16-bit-like raw capture with an integer-pitch, aligned lattice: random EIA, vignetted white."""
    rng = np.random.default_rng(seed)
    n = size // pitch
    margin = (size - n * pitch) // 2
    x = np.arange(size, dtype=np.float32)
    local = ((x - margin) % pitch - (pitch - 1) / 2) / pitch  # offset from the lens centre, in pitches
    profile = np.where((x >= margin) & (x < margin + n * pitch), 1.0 - 1.2 * local**2, 0.05).astype(np.float32)
    white = 40000.0 * profile[:, None] * profile[None, :] + 100.0
    dark = np.full((size, size), 100.0, np.float32) + rng.normal(0, 2, (size, size)).astype(np.float32)
    eia = (white - 100.0) * rng.random((size, size), dtype=np.float32) + dark
    lattice = Lattice(pitch_x=pitch, pitch_y=pitch, offset=(margin + (pitch - 1) / 2,) * 2, n_lenses=(n, n),
                      image_shape=(size, size))
    cap = Capture(eia=eia.astype(np.float32), white=white.astype(np.float32), dark=dark,
                  meta={"white_level": 65535.0, "bits": 16})
    return cap, lattice


def measure(fn, repeat: int) -> tuple[float, int, object]:
    times, out = [], None
    for _ in range(repeat):
        out = None
        gc.collect()
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    out = None
    gc.collect()
    tracemalloc.start()
    out = fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return min(times), peak, out


def accuracy_table(seed: int = 0) -> None:
    """Lattice and decode accuracy on simulated captures with known lattices (printed as a table)."""
    from scipy import ndimage as ndi

    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.lightfield import LightField

    rng = np.random.default_rng(seed)
    n, size, d = 9, 64, 0.5
    pad = 12
    base = ndi.gaussian_filter(rng.random((size + 2 * pad, size + 2 * pad)), 1.5).astype(np.float32)
    base = (base - base.min()) / np.ptp(base) * 0.8 + 0.1
    import cv2

    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    views = np.stack([np.stack([cv2.remap(base, xx + pad + d * (u - 4), yy + pad + d * (v - 4), cv2.INTER_CUBIC)
                                for u in range(n)]) for v in range(n)])[..., None]
    lf = LightField(views.astype(np.float32))
    cases = [
        ("9 px, aligned", dict()),
        ("9.37 px, 0.7 deg, offset (0.3, 0.6)", dict(pitch=9.37, rotation_deg=0.7, offset=(0.3, 0.6))),
        ("9.5 x 9.3 px, -1 deg", dict(pitch=(9.5, 9.3), rotation_deg=-1.0)),
        ("11 px, 0.25 deg, strong vignetting", dict(pitch=11.0, rotation_deg=0.25, vignetting=0.5,
                                                   field_vignetting=0.4, read_noise=20.0)),
        ("12.73 px, 1 deg, 8-bit, noisy", dict(pitch=12.73, rotation_deg=1.0, offset=(0.9, 0.2),
                                              shot_noise=2000.0, bits=8)),
    ]
    print("| simulated lattice | pitch error (px) | rotation error (deg) | max centre error (px) | "
          "decode path | PSNR all views (dB) | PSNR inner 7x7 (dB) |")
    print("|---|---|---|---|---|---|---|")
    for name, kw in cases:
        cap = simulate_capture(lf, seed=seed + 1, **kw)
        truth = Lattice.from_dict(cap.meta["lattice"])
        lat = estimate_lattice(cap.white)
        perr = max(abs(lat.pitch_x - truth.pitch_x), abs(lat.pitch_y - truth.pitch_y))
        rerr = abs(lat.rotation_deg - truth.rotation_deg)
        cerr = float(np.abs(lat.centres() - truth.centres()).max())
        out = decode(cap, lattice=lat, views_per_lens=n)
        b = 3

        def psnr(a, r):
            e = float(((a[:, :, b:-b, b:-b] - r[:, :, b:-b, b:-b]) ** 2).mean())
            return 10 * np.log10(1 / e)

        print(f"| {name} | {perr:.4f} | {rerr:.4f} | {cerr:.3f} | {'reshape' if out.meta['exact'] else 'resample'} "
              f"| {psnr(out.views, lf.views):.1f} | {psnr(out.views[1:-1, 1:-1], lf.views[1:-1, 1:-1]):.1f} |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=positive_int, default=4028)
    ap.add_argument("--pitch", type=positive_int, default=53)
    ap.add_argument("--repeat", type=positive_int, default=3)
    ap.add_argument("--skip-estimate", action="store_true", help="do not time the lattice estimation")
    ap.add_argument("--accuracy", action="store_true", help="also print the accuracy on simulated captures")
    add_reference_args(ap)
    args = ap.parse_args(argv)
    check_json_arg(ap, args)
    if args.size < 4 * args.pitch:
        ap.error(f"--size {args.size} holds fewer than 4x4 lenses of --pitch {args.pitch} px")
    ref = get_reference(args)
    print("## Reference figures of this machine\n")
    print(format_reference(ref) + "\n")
    if args.accuracy:
        accuracy_table()
        print()
    # the process's first decode imports numba and loads the compiled kernel (about 1 s): not timed
    small, small_lattice = make_capture(4 * args.pitch, args.pitch)
    decode(small, lattice=small_lattice)
    del small
    cap, lattice = make_capture(args.size, args.pitch)
    in_bytes = cap.eia.nbytes
    bw = ref["copy_Bps"]
    rows = []
    t, peak, lf = measure(lambda: decode(cap, lattice=lattice), args.repeat)
    assert lf.meta["exact"], "the benchmark lattice must take the exact-reshape path"
    rows.append(("decode, white + dark, lattice given", t, peak, lf.views.shape))
    t, peak, lf = measure(lambda: decode(Capture(eia=cap.eia, meta=cap.meta), lattice=lattice), args.repeat)
    rows.append(("decode, no white / dark, lattice given", t, peak, lf.views.shape))
    if not args.skip_estimate:
        t, peak, lat = measure(lambda: estimate_lattice(cap.white), 1)
        step = "estimate_lattice (white frame), once per set-up"
        if abs(lat.pitch - args.pitch) >= 0.01:  # timed all the same, but not a right answer
            step = f"estimate_lattice: WRONG, pitch {lat.pitch:.2f} px at {lat.rotation_deg:.1f} deg"
        rows.append((step, t, peak, lat.n_lenses))
    print(f"EIA {args.size}x{args.size} px float32 ({in_bytes / 2**20:.0f} MiB), pitch {args.pitch} px, "
          f"{args.size // args.pitch}x{args.size // args.pitch} lenses")
    print(f"reference copy bandwidth (array bytes/s): {bw / 1e9:.2f} GB/s; one copy of the EIA: "
          f"{in_bytes / bw * 1e3:.1f} ms")
    print()
    print(f"| {'step':<50} | {'time (s)':>8} | {'peak extra memory':>18} | {'x input':>7} | output |")
    print(f"|{'-' * 52}|{'-' * 10}|{'-' * 20}|{'-' * 9}|--------|")
    for name, t, peak, shape in rows:
        print(f"| {name:<50} | {t:8.3f} | {peak / 2**20:14.0f} MiB | {peak / in_bytes:7.2f} | {shape} |")
    if args.json:
        write_json(args.json, {"reference": ref, "eia_bytes": in_bytes, "pitch": args.pitch, "rows": [
            {"step": n, "best_s": t, "peak_bytes": peak, "output": list(shape)} for n, t, peak, shape in rows]})


if __name__ == "__main__":
    sys.exit(run_main(main))
