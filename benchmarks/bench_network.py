"""Network inference speed, FLOP/s and memory on a 512x512 9x9 scene, beside the machine's reference.

Run ``PYTHONPATH=src python benchmarks/bench_network.py`` (about 2-3 minutes on 2 cores). It prints:

1. the machine's reference figures (`reference.py`: measured fp32 / bf16 matmul peak, copy bandwidth,
   cores, AMX flags);
2. the FLOPs of the network at the scene size (`flops.py`, counted from the layer shapes);
3. the shipped path, `iimdepth.models.inference.predict_star`, in fp32 and bf16 (``precision="auto"``
   on this CPU): best time, achieved TFLOP/s and its share of the measured fp32 / bf16 matmul peaks, peak
   RSS; and, when the shipped weights and the antinous scene exist, the MSE x100 against GT of both
   predictions and their difference (issue 9: must be < 0.01);
4. ``--variants`` (default on): speed-up candidates measured on *copies* of the model at
   ``--variant-size`` (the shipped code is not changed): channels-last weights, bf16 weights instead of
   autocast, fused conv+ReLU, tiles, a two-stage tiled forward, parallel tiles, one vs two threads,
   optionally TorchScript freeze (``--jit``) and ``torch.compile`` (``--compile``). Rounds are interleaved and the best of each is kept, so
   background load hits all variants alike; each variant's max |difference| to the fp32 output is shown.

The scene is antinous (``../shared/data/hci/antinous``) when present, else a seeded random light field;
the weights are the shipped ones when present, else a seeded random initialisation (speed does not
depend on the weights; accuracy then is skipped).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from reference import (  # noqa: E402
    PeakMemory, add_reference_args, best_time, check_json_arg, format_reference, get_reference, positive_int,
    run_main, table, training_running, write_json,
)

ANTINOUS = HERE.parent.parent / "shared" / "data" / "hci" / "antinous"


# -- inputs ------------------------------------------------------------------------------------------
def load_scene(size: int, *, scene: Path | None = None) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Star tensor ``(4, 9, 3, size, size)``, its GT disparity (or None) and a description.

    Random views stand in only for the default scene (antinous) where it is missing or too small; a
    `scene` that was named and is smaller than `size` is an `InputError`."""
    from iimdepth.epi import star_tensor
    from iimdepth.errors import InputError

    named, scene = scene is not None, ANTINOUS if scene is None else scene
    if scene.exists():
        from iimdepth.io.hci import read_hci

        lf = read_hci(scene)
        h, w = lf.views.shape[2:4]
        if h >= size and w >= size:
            y0, x0 = (h - size) // 2, (w - size) // 2
            star = star_tensor(lf.star(n_views=9, interval=1))[..., y0:y0 + size, x0:x0 + size]
            gt = None if lf.disparity is None else lf.disparity[y0:y0 + size, x0:x0 + size]
            return np.ascontiguousarray(star), gt, f"{scene.name} ({size}x{size} crop of {h}x{w}, 9x9 views)"
        if named:
            raise InputError(f"{scene}: its views are {h}x{w} px, smaller than the {size} px asked for "
                             "(--size / --variant-size)")
    rng = np.random.default_rng(0)
    views = rng.random((9, 9, size, size, 3), dtype=np.float32)
    from iimdepth.lightfield import LightField

    return star_tensor(LightField(views).star(n_views=9, interval=1)), None, f"random {size}x{size} 9x9 views"


def load_model(weights: Path | None = None) -> tuple[Any, str]:
    """`weights`, else the shipped network (fp32, eval), else a seeded random initialisation."""
    import torch

    from iimdepth.models.inference import DEFAULT_WEIGHTS, load_weights

    if weights is not None:
        return load_weights(weights), f"weights {weights}"
    if DEFAULT_WEIGHTS.is_file():
        return load_weights(DEFAULT_WEIGHTS), f"shipped weights {DEFAULT_WEIGHTS.name}"
    from iimdepth.models import build_model

    torch.manual_seed(0)
    return build_model("cnn3d2d").eval(), "random init (no shipped weights)"


# -- model variants (copies of the model; the fast paths themselves live in iimdepth.models.fast_cpu) --
from iimdepth.models.fast_cpu import TwoStageCNN3D2D, fast_cpu_model  # noqa: E402
from iimdepth.compute import to_channels_last  # noqa: E402


class _Skip(Exception):
    pass


def tiled(model, x, mean, tile: int):
    """Whole-image result from tiles of `tile` output pixels with ``model.margin`` context (as predict_star)."""
    import torch

    h, w = x.shape[-2:]
    m = int(model.margin)
    out = torch.empty(h, w, dtype=torch.float32)
    for y0 in range(0, h, tile):
        for x0 in range(0, w, tile):
            y1, x1 = min(h, y0 + tile), min(w, x0 + tile)
            a0, a1, b0, b1 = max(0, y0 - m), min(h, y1 + m), max(0, x0 - m), min(w, x1 + m)
            y = model(x[..., a0:a1, b0:b1], mean=mean)[0].float()
            out[y0:y1, x0:x1] = y[y0 - a0:y1 - a0, x0 - b0:x1 - b0]
    return out


def build_variants(net, x32: "torch.Tensor", *, compile_: bool, tiles: tuple[int, ...],
                   jit: bool = False, bf16: bool = True) -> list[dict[str, Any]]:
    """Each variant: name, a zero-argument ``run`` returning the (H, W) fp32 map, setup seconds, note.

    ``bf16=False`` (a CPU without fast bf16 kernels, `iimdepth.compute.bf16_fast`): the fp32 variants only."""
    import torch

    mean = net.cuboid_mean(x32)
    out: list[dict[str, Any]] = []

    def add(name, fn, setup=0.0, note="", threads=None):
        out.append(dict(name=name, run=fn, setup_s=setup, note=note, threads=threads))

    add("fp32 (reference path)", lambda: net(x32)[0].float())
    cl32 = to_channels_last(copy.deepcopy(net))
    if not bf16:
        add("fp32 + channels-last weights", lambda: cl32(x32)[0].float())
        fused32 = fast_cpu_model(net, dtype="fp32")
        add("fp32 + channels-last + fused conv+ReLU", lambda: fused32(x32)[0].float())
        for t in tiles:
            two = TwoStageCNN3D2D(net, tile=t, dtype="fp32")
            add(f"fp32 two-stage, {t} px tiles", lambda two=two: two(x32, mean)[0],
                note="TwoStageCNN3D2D(dtype='fp32')")
        nthreads = torch.get_num_threads()
        if tiles and nthreads > 1:
            twop = TwoStageCNN3D2D(net, tile=tiles[0], dtype="fp32", workers=nthreads)
            add(f"fp32 two-stage {tiles[0]} px, {nthreads} tiles in parallel x 1 thread (shipped fp32 path)",
                lambda: twop(x32, mean)[0], note="predict_star(precision='fp32')")
        return out
    xb = x32.to(torch.bfloat16)
    auto = lambda: torch.autocast("cpu", dtype=torch.bfloat16)  # noqa: E731

    def run_auto():
        with auto():
            return net(x32)[0].float()

    add("bf16 autocast (predict_star fast=False)", run_auto)

    def run_auto_cl():
        with auto():
            return cl32(x32)[0].float()

    add("bf16 autocast + channels-last weights", run_auto_cl)
    bcl = to_channels_last(copy.deepcopy(net).to(torch.bfloat16))
    add("bf16 weights + channels-last", lambda: bcl(xb, mean=mean)[0].float(), note="model.to(bfloat16)")
    try:
        fused = fast_cpu_model(net)
        fused(x32[..., :16, :16], mean=mean)
        add("bf16 weights + channels-last + fused conv+ReLU", lambda: fused(x32, mean=mean)[0].float(),
            note="fast_cpu_model(): mkldnn._convolution_pointwise, fp32 input")
        for t in tiles:
            add(f"  same, tiles {t}", lambda t=t: tiled(fused, x32, mean, t),
                note=f"{t}x{t} output tiles, {net.margin} px context")
        try:
            for t in tiles:
                two = TwoStageCNN3D2D(net, tile=t)
                add(f"two-stage: 3D tiles with 4 px context, 2D tiles, {t} px", lambda two=two: two(x32, mean)[0],
                    note="TwoStageCNN3D2D: + first layer as 2D conv over 3 views x 3 channels")
        except Exception as exc:
            add("two-stage tiled", None, note=f"failed: {type(exc).__name__}: {exc}"[:120])
        if tiles:
            nthreads = torch.get_num_threads()
            if nthreads > 1:
                twop = TwoStageCNN3D2D(net, tile=tiles[0], workers=nthreads)
                add(f"two-stage {tiles[0]} px, {nthreads} tiles in parallel x 1 thread",
                    lambda: twop(x32, mean)[0], note="inter-op parallelism over tiles (thread pool)")
            two1 = TwoStageCNN3D2D(net, tile=tiles[0])
            add(f"two-stage {tiles[0]} px, 1 thread", lambda: two1(x32, mean)[0], threads=1,
                note="thread scaling: compare with the two-stage row")
        fused32 = fast_cpu_model(net, dtype="fp32")
        add("fp32 + channels-last + fused conv+ReLU", lambda: fused32(x32)[0].float())
    except Exception as exc:
        add("fused conv+ReLU", None, note=f"failed: {type(exc).__name__}: {exc}"[:120])
    t0 = time.perf_counter()
    try:
        if not jit:
            raise _Skip
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            frozen = torch.jit.freeze(torch.jit.trace(bcl, (xb,), check_trace=False))
            frozen(xb)  # the first call runs the fusion passes
        add("bf16 channels-last + jit.trace/freeze", lambda: frozen(xb)[0].float(),
            setup=time.perf_counter() - t0, note="oneDNN conv+ReLU fusion; setup = trace + first call")
    except _Skip:
        pass
    except Exception as exc:  # report, do not abort the benchmark
        add("bf16 channels-last + jit.trace/freeze", None, note=f"failed: {type(exc).__name__}: {exc}"[:120])
    if compile_:
        t0 = time.perf_counter()
        try:
            import torch._inductor.config as ind

            ind.freezing = True
            comp = torch.compile(bcl)
            comp(xb, mean=mean)
            add("bf16 channels-last + torch.compile (freezing)", lambda: comp(xb, mean=mean)[0].float(),
                setup=time.perf_counter() - t0, note="inductor; setup = compile + first call")
        except Exception as exc:
            add("bf16 channels-last + torch.compile", None, note=f"failed: {type(exc).__name__}: {exc}"[:120])
    return out


def run_variants(variants: list[dict[str, Any]], *, repeat: int) -> None:
    """Interleaved rounds; stores ``best_s`` and ``result`` in each variant dict."""
    import torch

    threads = torch.get_num_threads()
    with torch.inference_mode():
        for rnd in range(repeat + 1):  # round 0 is the warm-up
            for v in variants:
                if v["run"] is None:
                    continue
                torch.set_num_threads(v["threads"] or threads)
                try:
                    t0 = time.perf_counter()
                    res = v["run"]()
                    dt = time.perf_counter() - t0
                finally:
                    torch.set_num_threads(threads)
                if rnd == 0:
                    v["result"] = res.numpy().copy()
                    v["first_s"] = dt
                else:
                    v["best_s"] = min(v.get("best_s", float("inf")), dt)


# -- main ----------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    import torch

    from flops import model_flops, total_flops
    from iimdepth.models.inference import predict_star

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=positive_int, default=512, help="scene side (default 512)")
    p.add_argument("--repeat", type=positive_int, default=2, help="timed runs per mode (best kept; default 2)")
    p.add_argument("--no-fp32", action="store_true", help="skip the slow fp32 shipped-path timing")
    p.add_argument("--variants", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--variant-size", type=positive_int, default=512, help="scene side for the variants (default 512)")
    p.add_argument("--tiles", type=positive_int, nargs="*", default=[128], help="tile sides tried as variants")
    p.add_argument("--memory-tiles", type=positive_int, nargs="*", default=[128, 256],
                   help="tile sides for the peak-memory table of predict_star (none: skip)")
    p.add_argument("--jit", action="store_true", help="also try torch.jit.trace + freeze")
    p.add_argument("--compile", action="store_true", help="also try torch.compile (slow to compile)")
    p.add_argument("--scene", type=Path, default=None, help="HCI folder (default: shared antinous)")
    p.add_argument("--weights", type=Path, default=None, help="a .safetensors file (default: the shipped weights)")
    add_reference_args(p)
    args = p.parse_args(argv)
    check_json_arg(p, args)
    if args.scene is not None and not args.scene.is_dir():  # only the default falls back to random views
        p.error(f"--scene {args.scene}: no such folder")

    ref = get_reference(args)
    print("## Reference figures of this machine\n")
    print(format_reference(ref))
    if training_running():
        print("\n** WARNING: an 'iimdepth train' process is running; the timings below are not representative **")
    peak32, peak16 = ref["peak_fp32_flops"], ref.get("peak_bf16_flops")
    from iimdepth.compute import bf16_fast

    has_bf16 = bf16_fast(torch.device("cpu")) and peak16 is not None
    pct16 = (lambda rate: 100 * rate / peak16) if peak16 else (lambda rate: float("nan"))  # noqa: E731

    net, weights_desc = load_model(args.weights)
    star, gt, scene_desc = load_scene(args.size, scene=args.scene)
    flop = total_flops(model_flops("cnn3d2d", args.size, args.size, **net.options))
    print(f"\n## Network cnn3d2d on {scene_desc}\n\n{weights_desc}; {flop / 1e12:.3f} TFLOP per pass "
          f"(layer shapes, benchmarks/flops.py); torch threads {torch.get_num_threads()}\n")

    results: dict[str, Any] = {"reference": ref, "size": args.size, "scene": scene_desc, "weights": weights_desc,
                               "flop": flop, "shipped": {}, "variants": []}
    rows = []
    preds: dict[str, np.ndarray] = {}
    # "bf16" = the default CPU path where bf16 is fast (iimdepth.models.fast_cpu); "bf16-autocast" =
    # predict_star(fast=False); "fp32" = the two-stage fp32 path (the default elsewhere); "fp32-plain" = the
    # model's own forward (predict_star(fast=False), the reference)
    modes = (["bf16", "bf16-autocast"] + ([] if args.no_fp32 else ["fp32"])) if has_bf16 else ["fp32", "fp32-plain"]
    default_mode = modes[0]
    for mode in modes:
        prec, fast = mode.split("-")[0], not mode.endswith(("autocast", "plain"))
        fn = lambda prec=prec, fast=fast: predict_star(  # noqa: E731
            net, star, precision=prec, tile=max(star.shape[-2:]), fast=fast)
        with PeakMemory(trace=False) as pm:
            t0 = time.perf_counter()
            preds[mode] = fn()
            first = time.perf_counter() - t0
        # fp32 is slow: its first run counts as one of the repeats (oneDNN set-up is small beside it).
        t = best_time(fn, repeat=args.repeat - (prec == "fp32"), warmup=0) if args.repeat > (prec == "fp32") else first
        t = min(t, first) if prec == "fp32" else t
        rate = flop / t
        rows.append([f"predict_star {mode}", t, first, rate / 1e12, 100 * rate / peak32, pct16(rate),
                     pm.rss_mib, pm.rss_delta_mib])
        results["shipped"][mode] = dict(best_s=t, first_s=first, flops=rate, rss_mib=pm.rss_mib,
                                        rss_delta_mib=pm.rss_delta_mib)
    print(table(rows, ["path", "best s", "first s", "TFLOP/s", "% fp32 peak", "% bf16 peak", "peak RSS MiB",
                       "RSS +MiB"]))
    if has_bf16:
        print(f"\nreference peaks: fp32 {peak32 / 1e12:.3f} TFLOP/s, bf16 {peak16 / 1e12:.3f} TFLOP/s; at the bf16 "
              f"peak this pass would take {flop / peak16:.2f} s (issue target: >= 60 % of it, i.e. "
              f"<= {flop / peak16 / 0.6:.2f} s)")
    else:
        print(f"\nreference peak: fp32 {peak32 / 1e12:.3f} TFLOP/s (bf16 not measured: "
              f"{ref.get('bf16_skipped', 'not fast here')}); at the fp32 peak this pass would take "
              f"{flop / peak32:.2f} s")
        d = np.abs(preds["fp32"] - preds["fp32-plain"])
        print(f"two-stage fp32 vs the plain forward: max |diff| {d.max():.2e} px")
        results["fp32_vs_plain_max_abs"] = float(d.max())

    if has_bf16 and "fp32" in preds:
        diff = np.abs(preds["bf16"] - preds["fp32"])
        line = f"\nbf16 vs fp32: max |diff| {diff.max():.4f} px, mean {diff.mean():.5f} px"
        results["bf16_vs_fp32"] = dict(max_abs=float(diff.max()), mean_abs=float(diff.mean()))
        if gt is not None and "random" not in weights_desc:
            from iimdepth.metrics import mse_x100

            m32, m16 = mse_x100(preds["fp32"], gt), mse_x100(preds["bf16"], gt)
            ma = mse_x100(preds["bf16-autocast"], gt)
            line += (f"; MSE x100 vs GT (15 px border): fp32 {m32:.4f}, bf16 {m16:.4f} (difference "
                     f"{m16 - m32:+.4f}, target |d| < 0.01; negative = bf16 more accurate), "
                     f"bf16 autocast {ma:.4f} ({ma - m32:+.4f})")
            results["bf16_vs_fp32"].update(mse_x100_fp32=m32, mse_x100_bf16=m16)
        else:
            line += "; MSE x100 vs GT skipped (needs the shipped weights and antinous)"
        print(line)

    if args.memory_tiles:
        mrows = [["whole image (tile %d)" % max(star.shape[-2:]), results["shipped"][default_mode]["rss_delta_mib"],
                  results["shipped"][default_mode]["best_s"]]]
        for t in args.memory_tiles:
            with PeakMemory(trace=False) as pm:
                t0 = time.perf_counter()
                predict_star(net, star, precision=default_mode, tile=t)
                dt = time.perf_counter() - t0
            mrows.append([f"tile {t}", pm.rss_delta_mib, dt])
            results.setdefault("memory_tiles", {})[t] = dict(rss_delta_mib=pm.rss_delta_mib, s=dt)
        print(f"\n## Peak memory of predict_star ({default_mode}) by tile size, {args.size}x{args.size} input of "
              f"{star.nbytes / 2**20:.0f} MiB (already resident)\n")
        print(table(mrows, ["tiling", "RSS +MiB", "s (one run)"]))

    if args.variants:
        s = args.variant_size
        vstar, vgt, vdesc = load_scene(s, scene=args.scene)
        score = vgt is not None and "random" not in weights_desc and min(vgt.shape) > 30
        x32 = torch.from_numpy(vstar[None].copy())
        vflop = total_flops(model_flops("cnn3d2d", s, s, **net.options))
        print(f"\n## Speed-up candidates on copies of the model, {vdesc} ({vflop / 1e12:.3f} TFLOP), "
              f"best of {args.repeat} interleaved rounds\n")
        variants = build_variants(net, x32, compile_=args.compile, tiles=tuple(args.tiles), jit=args.jit,
                                  bf16=has_bf16)
        run_variants(variants, repeat=args.repeat)
        base_name = "bf16 autocast (predict_star" if has_bf16 else "fp32 (reference path)"
        base = next(v for v in variants if v["name"].startswith(base_name))
        ref32 = variants[0]["result"]
        vrows = []
        if score:
            from iimdepth.metrics import mse_x100

            mse_ref = mse_x100(ref32, vgt)
        for v in variants:
            if v["run"] is None:
                vrows.append([v["name"], float("nan"), float("nan"), float("nan"), float("nan"), float("nan"),
                              float("nan"), float("nan"), v["note"]])
                continue
            rate = vflop / v["best_s"]
            dmse = abs(mse_x100(v["result"], vgt) - mse_ref) if score else float("nan")
            v["mse_x100_diff"] = dmse
            vrows.append([v["name"], v["best_s"], rate / 1e12, pct16(rate) if has_bf16 else 100 * rate / peak32,
                          base["best_s"] / v["best_s"],
                          float(np.abs(v["result"] - ref32).max()), dmse, v["setup_s"], v["note"]])
            results["variants"].append({k: v[k] for k in ("name", "best_s", "first_s", "setup_s", "note", "mse_x100_diff")}
                                       | {"flops": rate, "max_abs_vs_fp32": float(np.abs(v["result"] - ref32).max())})
        print(table(vrows, ["variant", "best s", "TFLOP/s", "% bf16 peak" if has_bf16 else "% fp32 peak",
                            "speed-up vs autocast" if has_bf16 else "speed-up vs fp32 forward",
                            "max |d| vs fp32 px", "|dMSE x100| vs fp32", "setup s", "note"]))
    if args.json:
        write_json(args.json, results, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
