"""Whole-command and per-stage times of ``iimdepth predict`` / ``iimdepth run``, the WMF, and EIA decoding.

Run ``PYTHONPATH=src python benchmarks/bench_pipeline.py`` (about 2 minutes on 2 cores). It prints the
machine's reference figures (`reference.py`), then:

1. **start-up**: ``python -c "import torch"`` and ``python -m iimdepth --help`` as fresh processes;
2. **``iimdepth predict SCENE --out DIR``** as a fresh process on the 512x512 9x9 scene (antinous when
   present): wall time start-up included (issue 9 target: <= 6 s), the network time the command prints,
   and the child's peak RSS (``os.wait4``);
3. **``iimdepth run``** (the `iimdepth.pipeline.run` job, in a fresh process): per-stage times from its
   ``metrics.json`` plus process start-up and imports, and peak RSS;
4. **WMF** (`iimdepth.refine.weighted_median`, the defaults of ``run``) on a 512x512 map guided by the
   centre view: best time and peak memory;
5. **decode** (`iimdepth.iim.decode.decode`) of a 4028x4028 integer-pitch EIA (the paper's size: 76x76
   lenses of 53x53 px) with a known lattice, against the measured copy bandwidth: the issue asks for
   >= 50 % of it, i.e. decode time <= 2x the time to copy the float32 EIA once; also with white and dark
   frames (flat-field path) and with the lattice estimated from the white frame; peak RSS against the
   input size (issue 4: <= 3x). The process's first decode (numba import and the compiled kernel's
   load) is timed separately, on a small capture.

Without shipped weights the network commands run with a seeded random initialisation saved to a
temporary weights file (speed does not depend on the values). ``--skip`` leaves sections out.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

from reference import (  # noqa: E402
    PeakMemory, add_reference_args, best_time, check_json_arg, format_reference, get_reference, positive_int,
    run_main, table, training_running, write_json,
)

ANTINOUS = REPO.parent / "shared" / "data" / "hci" / "antinous"
SECTIONS = ("startup", "predict", "run", "wmf", "decode")


# -- child processes -----------------------------------------------------------------------------------
def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO / "src") + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("TQDM_DISABLE", "1")
    return env


# Linux starts a child's ru_maxrss at the high-water mark of the process that spawned it (carried through
# vfork + exec), so a command started from this process (torch, the reference arrays: 0.2-1 GB) could never
# read below this process's own peak. Each command is therefore forked by this small launcher (os, sys and
# time only: about 9 MiB), which reports the command's wall time, exit code and rusage into argv[1].
LAUNCHER = r"""
import os, sys, time
t0 = time.perf_counter()
pid = os.fork()
if pid == 0:
    try:
        os.execvp(sys.argv[2], sys.argv[2:])
    finally:
        os._exit(127)
_, status, ru = os.wait4(pid, 0)
wall = time.perf_counter() - t0
with open(sys.argv[1], "w") as f:
    f.write(f"{wall!r} {os.waitstatus_to_exitcode(status)} {ru.ru_maxrss} {ru.ru_utime + ru.ru_stime!r}")
"""


def run_child(cmd: list[str], *, timeout: float = 600) -> dict[str, Any]:
    """Run `cmd`; return wall seconds, exit code, output and the child's own peak RSS (MiB, from wait4
    in `LAUNCHER`) and CPU seconds."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryDirectory(prefix="iimdepth-bench-child-") as d:
        stats = Path(d) / "rusage"
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-S", "-c", LAUNCHER, str(stats), *cmd], stdout=out,
                                stderr=subprocess.STDOUT, env=child_env(), cwd=REPO, start_new_session=True)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the launcher's own session: it and the command
            proc.wait()
        if stats.is_file():
            wall_s, rc, maxrss, cpu_s = stats.read_text().split()
            wall, rc, rss, cpu = float(wall_s), int(rc), int(maxrss) / 1024.0, float(cpu_s)
        else:  # killed at the timeout
            wall, rc, rss, cpu = time.perf_counter() - t0, proc.returncode, float("nan"), float("nan")
        out.seek(0)
        text = out.read().decode(errors="replace")
    return {"wall_s": wall, "rc": rc, "output": text, "rss_mib": rss, "cpu_s": cpu}


def best_child(cmd: list[str], repeat: int) -> dict[str, Any]:
    best = None
    for _ in range(repeat):
        r = run_child(cmd)
        if r["rc"] != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed (exit {r['rc']}):\n{r['output'][-2000:]}")
        if best is None or r["wall_s"] < best["wall_s"]:
            best = r
    return best


def weights_file(tmp: Path) -> tuple[str, str]:
    """``"auto"`` (the shipped network the commands choose here), or a seeded random cnn3d2d saved into `tmp`."""
    from iimdepth.models.inference import PAPER_WEIGHTS, SLIM_WEIGHTS, choose_weights, save_weights

    if PAPER_WEIGHTS.is_file() and SLIM_WEIGHTS.is_file():
        return "auto", f"shipped weights, auto: {choose_weights('auto', 'cpu')[0].name}"
    import torch

    from iimdepth.models import build_model

    torch.manual_seed(0)
    return str(save_weights(build_model("cnn3d2d"), tmp / "random.safetensors")), "random init (no shipped weights)"


def has_command(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(f"iimdepth.commands.{name}") is not None


# -- sections ------------------------------------------------------------------------------------------
def bench_startup(repeat: int) -> list[list[Any]]:
    rows = []
    for label, cmd in (("python -c 'import torch'", [sys.executable, "-c", "import torch"]),
                       ("python -c 'import iimdepth.cli'", [sys.executable, "-c", "import iimdepth.cli"]),
                       ("iimdepth --help", [sys.executable, "-m", "iimdepth", "--help"])):
        r = best_child(cmd, repeat)
        rows.append([label, r["wall_s"], r["cpu_s"], r["rss_mib"]])
    return rows


def bench_predict(scene: Path, weights: str, tmp: Path, repeat: int, precision: str) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "iimdepth", "predict", str(scene), "--out", str(tmp / f"predict_{precision}"),
           "--weights", str(weights), "--precision", precision]
    r = best_child(cmd, repeat)
    m = re.search(r"in ([0-9.]+) s", r["output"])
    r["network_s"] = float(m.group(1)) if m else float("nan")
    w = re.search(r"\((\S+\.safetensors), width", r["output"])
    r["command"] = (f"iimdepth predict {scene.name} --precision {precision}"
                    + (f" --weights {weights}" if weights in ("paper", "slim") else "")
                    + (f" ({w.group(1)})" if w else ""))
    return r


RUN_SCRIPT = r"""
import json, sys, time
t0 = time.perf_counter()
from iimdepth.pipeline import run, RunSettings
t_import = time.perf_counter() - t0
# argv[4] "default": the default method (the shipped weights); else that method with the weights argv[3]
settings = (RunSettings(progress=False) if sys.argv[4] == "default" else
            RunSettings(method=sys.argv[4], method_options={"weights": sys.argv[3]}, progress=False))
res = run(sys.argv[1], sys.argv[2], settings)
print("BENCH-JSON " + json.dumps({"import_s": t_import, "timings_s": res.metrics["timings_s"],
                                  "method": res.metrics["method"]["name"]}))
"""


def bench_run(scene: Path, weights: Path, tmp: Path, repeat: int, method: str = "cnn3d2d") -> dict[str, Any]:
    """``iimdepth run`` in a fresh process with `method` (``"default"``: the command's default)."""
    r = best_child([sys.executable, "-c", RUN_SCRIPT, str(scene), str(tmp / f"run_{method}"), str(weights), method],
                   repeat)
    line = next(x for x in r["output"].splitlines() if x.startswith("BENCH-JSON "))
    r.update(json.loads(line[len("BENCH-JSON "):]))
    return r


def bench_wmf(scene: Path | None, repeat: int) -> dict[str, Any]:
    from iimdepth.refine import weighted_median

    if scene is not None and scene.exists():
        from iimdepth.io.hci import read_hci

        lf = read_hci(scene)
        guide = lf.centre_view
        gt = lf.disparity if lf.disparity is not None else np.zeros(guide.shape[:2], np.float32)
        desc = f"{scene.name} centre view, GT + noise"
    else:
        rng0 = np.random.default_rng(0)
        guide = rng0.random((512, 512, 3), dtype=np.float32)
        gt = np.zeros((512, 512), np.float32)
        desc = "random guide, zeros + noise"
    rng = np.random.default_rng(1)
    disp = (gt + rng.normal(0, 0.1, gt.shape)).astype(np.float32)
    fn = lambda: weighted_median(disp, guide, radius=7, sigma=25.5)  # noqa: E731
    with PeakMemory() as pm:
        fn()
    t = best_time(fn, repeat=repeat, warmup=0)
    return {"desc": f"{disp.shape[0]}x{disp.shape[1]}, {desc}, radius 7, sigma 25.5", "best_s": t,
            "rss_delta_mib": pm.rss_delta_mib, "traced_mib": pm.traced_mib}


def synthetic_eia(size: int = 4028, pitch: int = 53, channels: int = 3, *, seed: int = 0):
    """A `Capture`-ready float32 EIA of `size` x `size` px (lens cells of `pitch` px), white and dark frames."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:pitch, 0:pitch].astype(np.float32)
    c = (pitch - 1) / 2
    vignette = 1.0 - 0.5 * (((yy - c) ** 2 + (xx - c) ** 2) / (c * c * 2))  # brighter at each lens centre
    n = size // pitch
    white = np.tile(vignette, (n, n)) * 3500.0 + 300.0
    white = np.repeat(white[..., None], channels, axis=2).astype(np.float32)
    dark = np.full_like(white, 300.0)
    eia = (dark + (white - dark) * rng.random(white.shape, dtype=np.float32)).astype(np.float32)
    return eia, white, dark


def bench_decode(ref: dict[str, Any], repeat: int, *, size: int = 4028, pitch: int = 53) -> dict[str, Any]:
    from iimdepth.errors import InputError
    from iimdepth.io.capture import Capture
    from iimdepth.iim.decode import decode
    from iimdepth.iim.grid import Lattice

    # The first decode of a process imports numba and loads the compiled correction kernel (from numba's
    # on-disk cache; a cold cache compiles it, about 1.5 s): measured once on a small capture, so that
    # the memory figures below are those of the decode itself.
    small = synthetic_eia(4 * pitch, pitch)
    small_lattice = Lattice(pitch_x=float(pitch), pitch_y=float(pitch), offset=((pitch - 1) / 2, (pitch - 1) / 2),
                            n_lenses=(4, 4), image_shape=(4 * pitch, 4 * pitch))
    with PeakMemory(trace=False) as pm:
        t0 = time.perf_counter()
        decode(Capture(small[0], white=small[1], dark=small[2], meta={"white_level": 4095.0, "bits": 12}),
               lattice=small_lattice)
        t_load = time.perf_counter() - t0
    kernel_load = {"s": t_load, "rss_delta_mib": pm.rss_delta_mib}
    del small
    eia, white, dark = synthetic_eia(size, pitch)
    n = size // pitch
    lattice = Lattice(pitch_x=float(pitch), pitch_y=float(pitch), offset=((pitch - 1) / 2, (pitch - 1) / 2),
                      n_lenses=(n, n), image_shape=(size, size))
    meta = {"white_level": 4095.0, "bits": 12}
    fp = pitch - 0.3
    nf = int(size // fp) - 1
    fractional = Lattice(pitch_x=fp, pitch_y=fp, offset=(fp / 2 + 3, fp / 2 + 3), n_lenses=(nf, nf),
                         image_shape=(size, size))
    cap_plain = Capture(eia, meta=meta)
    cap_ff = Capture(eia, white=white, dark=dark, meta=meta)
    copy_dst = np.empty_like(eia)
    t_copy = best_time(lambda: np.copyto(copy_dst, eia), repeat=5)
    del copy_dst
    # A copy into a fresh array also pays for the kernel handing out (and zeroing) new pages, as any
    # function that returns a new array does.
    t_copy_alloc = best_time(lambda: eia.copy(), repeat=5)
    rows, out = [], {"eia": f"{size}x{size}x{eia.shape[2]} float32 ({eia.nbytes / 2**20:.0f} MiB), "
                            f"{n}x{n} lenses of {pitch} px", "copy_s": t_copy, "copy_alloc_s": t_copy_alloc, "kernel_load": kernel_load,
                            "cases": []}
    # a series of frames decoded into one kept buffer (decode(out=)) skips the fresh pages
    kept = np.empty_like(eia)
    # (label, call, full frames the pass reads + writes: the traffic it needs at the least; a copy
    # reads one and writes one, and the reference bandwidth counts that as one array's bytes)
    cases = [("known lattice, no white/dark", lambda: decode(cap_plain, lattice=lattice, normalize=None), 2),
             ("same, into a kept buffer (out=)",
              lambda: decode(cap_plain, lattice=lattice, normalize=None, out=kept), 2),
             ("known lattice, white + dark (flat field)", lambda: decode(cap_ff, lattice=lattice), 4),
             ("same, into a kept buffer (out=)", lambda: decode(cap_ff, lattice=lattice, out=kept), 4),
             ("lattice estimated from the white frame", lambda: decode(cap_ff, pitch=float(pitch)), 4),
             # a real lens array's pitch is no whole number of pixels: views resampled per lens (the
             # frames' content does not change the work)
             (f"non-integer pitch {pitch - 0.3:g} px (resampled), known lattice, white + dark",
              lambda: decode(cap_ff, lattice=fractional), 4)]
    for label, fn, frames in cases:
        try:
            with PeakMemory(trace=False) as pm:
                lf = fn()
        except InputError as exc:  # e.g. too few lenses in a small --eia-size for the lattice fit
            out["cases"].append({"case": label, "failed": str(exc)})
            continue
        views_shape = lf.views.shape
        exact = lf.meta.get("exact")
        del lf
        t = best_time(fn, repeat=repeat, warmup=0)
        case = {"case": label, "best_s": t, "copy_ratio": t_copy / t, "copy_alloc_ratio": t_copy_alloc / t,
                "frames_moved": frames, "bandwidth_ratio": (frames / 2) * eia.nbytes / t / ref["copy_Bps"],
                "rss_delta_mib": pm.rss_delta_mib,
                "rss_x_input": pm.rss_delta_mib * 2**20 / eia.nbytes, "views": views_shape, "exact": exact}
        out["cases"].append(case)
    return out


# -- main ----------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", type=Path, default=ANTINOUS, help="512x512 9x9 HCI folder (default: antinous)")
    p.add_argument("--repeat", type=positive_int, default=2, help="runs per measurement, best kept (default 2)")
    p.add_argument("--skip", nargs="*", default=[], choices=SECTIONS, help="sections to leave out")
    p.add_argument("--eia-size", type=positive_int, default=4028, help="EIA side in px (default 4028)")
    p.add_argument("--pitch", type=positive_int, default=53, help="lens pitch in px (default 53)")
    add_reference_args(p)
    args = p.parse_args(argv)
    check_json_arg(p, args)
    if "decode" not in args.skip and args.eia_size < 4 * args.pitch:
        p.error(f"--eia-size {args.eia_size} holds fewer than 4x4 lenses of --pitch {args.pitch} px")
    results: dict[str, Any] = {}

    ref = get_reference(args)
    results["reference"] = ref
    from iimdepth.compute import compute_path, describe

    compute_line = compute_path("cpu")
    results["compute"] = compute_line
    isa_note = f"ISA {compute_line['isa']}, {compute_line['precision']}"
    print(f"compute path: {describe(compute_line)}\n")
    print("## Reference figures of this machine\n")
    print(format_reference(ref))
    if training_running():
        print("\n** WARNING: an 'iimdepth train' process is running; the timings below are not representative **")
    scene_ok = args.scene.exists()

    with tempfile.TemporaryDirectory(prefix="iimdepth-bench-") as tmpd:
        tmp = Path(tmpd)
        if "startup" not in args.skip:
            rows = bench_startup(args.repeat)
            results["startup"] = rows
            print("\n## Start-up (fresh processes, best of %d)\n" % args.repeat)
            print(table(rows, ["command", "wall s", "CPU s", "peak RSS MiB"]))
        weights, wdesc = (weights_file(tmp) if {"predict", "run"} - set(args.skip) else (None, ""))
        if "predict" not in args.skip:
            if not scene_ok:
                print(f"\n(predict skipped: {args.scene} not found)")
            else:
                rows = []
                results["predict"] = {}
                runs = [("auto", weights, args.repeat)]
                if compute_line["precision"] == "bf16":
                    runs.append(("fp32", weights, 1))
                elif weights == "auto":  # fp32 here: the other shipped network beside the one auto takes
                    from iimdepth.models.inference import SLIM_WEIGHTS, choose_weights

                    other = "paper" if choose_weights("auto", "cpu")[0] == SLIM_WEIGHTS else "slim"
                    runs.append((other, other, 1))
                for key, w, rep in runs:
                    prec = "fp32" if key == "fp32" else "auto"
                    r = bench_predict(args.scene, w, tmp, rep, prec)
                    results["predict"][key] = {k: r[k] for k in ("wall_s", "network_s", "rss_mib", "cpu_s", "command")}
                    rows.append([r["command"], r["wall_s"], r["network_s"],
                                 r["wall_s"] - r["network_s"], r["rss_mib"]])
                print(f"\n## iimdepth predict on {args.scene.name} (fresh process, {wdesc}), {isa_note}\n")
                print(table(rows, ["command", "wall s (start-up incl.)", "network s", "rest s", "peak RSS MiB"]))
                print(f"\ntargets: wall <= 6 s with fast bf16 (issue 9), <= 20 s on an AVX2-only CPU (issue 17); "
                      f"this run: {isa_note}")
        if "run" not in args.skip:
            if not scene_ok:
                print(f"\n(run skipped: {args.scene} not found)")
            else:
                for method in ("cnn3d2d", "default"):
                    try:
                        r = bench_run(args.scene, weights, tmp, args.repeat, method)
                    except (RuntimeError, StopIteration) as exc:
                        print(f"\n(run --method {method} failed: {exc})")
                        continue
                    t = r["timings_s"]
                    rows = [["process start + imports", r["wall_s"] - t["total"]]]
                    rows += [[k, v] for k, v in t.items() if k != "total"]
                    rows.append(["total (wall, fresh process)", r["wall_s"]])
                    key = "run" if method == "cnn3d2d" else "run_default"
                    results[key] = {k: r[k] for k in ("wall_s", "rss_mib", "cpu_s", "timings_s", "import_s", "method")}
                    what = (f"method cnn3d2d ({wdesc})" if method == "cnn3d2d" else
                            f"the default method ({r['method']}, shipped weights)")
                    print(f"\n## iimdepth run on {args.scene.name}, {what}, per stage, {isa_note}\n")
                    print(table(rows, ["stage", "s"]))
                    print(f"\npeak RSS {r['rss_mib']:.0f} MiB; import of iimdepth.pipeline {r['import_s']:.2f} s")
                    if method == "default":
                        print(f"target (issue 17): the default run <= 30 s on an AVX2-only CPU; this run: {isa_note}")
        if "wmf" not in args.skip:
            r = bench_wmf(args.scene, max(2, args.repeat))
            results["wmf"] = r
            print("\n## Weighted median filter\n")
            print(table([[r["desc"], r["best_s"], r["rss_delta_mib"], r["traced_mib"]]],
                        ["input", "best s", "RSS +MiB", "traced peak MiB"]))
    if "decode" not in args.skip:
        r = bench_decode(ref, args.repeat, size=args.eia_size, pitch=args.pitch)
        results["decode"] = r
        bw = ref["copy_Bps"]
        print(f"\n## Decode of a {r['eia']}\n")
        print(f"the same float32 EIA copied: np.copyto into an existing array {r['copy_s'] * 1e3:.1f} ms "
              f"(reference copy bandwidth {bw / 1e9:.2f} GB/s), .copy() into a new array "
              f"{r['copy_alloc_s'] * 1e3:.1f} ms; issue 9 target: decode at >= 50 % of copy bandwidth "
              f"(copy time / decode time >= 0.5); issue 4: <= 1 s, peak <= 3x input. 'bandwidth %': the "
              f"frames the pass must read and write at the least (EIA + output = one copy; + white + dark "
              f"with the flat field = two copies) per second, against the reference copy bandwidth. The "
              f"process's first decode (numba import, compiled kernel loaded) took {r['kernel_load']['s']:.2f} s "
              f"and +{r['kernel_load']['rss_delta_mib']:.0f} MiB RSS, before these rows\n")
        nan = float("nan")
        rows = [[c["case"], c["best_s"], 100 * c["copy_ratio"], 100 * c["copy_alloc_ratio"],
                 100 * c["bandwidth_ratio"], c["rss_delta_mib"], c["rss_x_input"], "x".join(map(str, c["views"])),
                 c["exact"]] if "failed" not in c else [c["case"], nan, nan, nan, nan, nan, nan,
                                                        "failed: " + c["failed"][:100], ""] for c in r["cases"]]
        print(table(rows, ["case", "best s", "% of copyto speed", "% of .copy() speed", "bandwidth %", "RSS +MiB",
                           "x input", "views", "exact reshape"]))
    if args.json:
        write_json(args.json, results, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
