"""Smoke tests of benchmarks/: the FLOP counter against hand-computed counts, and the argument and file
helpers every benchmark shares (no timing)."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def flops():
    sys.path.insert(0, str(BENCH))
    try:
        spec = importlib.util.spec_from_file_location("bench_flops", BENCH / "flops.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules["bench_flops"] = mod  # dataclasses look their module up here
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop("bench_flops", None)
        sys.path.remove(str(BENCH))


class Tiny(nn.Module):
    """Conv3d (VALID) -> squeeze views -> grouped Conv2d (SAME) -> Linear over channels."""

    def __init__(self) -> None:
        super().__init__()
        self.c3 = nn.Conv3d(2, 4, kernel_size=3)  # (1,2,3,6,7) -> (1,4,1,4,5)
        self.c2 = nn.Conv2d(4, 6, kernel_size=3, padding=1, groups=2)  # -> (1,6,4,5)
        self.fc = nn.Linear(6, 3, bias=False)  # on (1,4,5,6) -> (1,4,5,3)

    def forward(self, x):
        y = self.c2(torch.relu(self.c3(x)).squeeze(2))
        return self.fc(y.permute(0, 2, 3, 1))


def test_tiny_model_count_matches_hand_count(flops):
    counts = flops.count_flops(Tiny(), torch.rand(1, 2, 3, 6, 7))
    by_name = {c.name: c for c in counts}
    # Conv3d: 4 maps x 1 x 4 x 5 outputs, each 2 channels x 27 taps.
    assert by_name["c3"].macs == (4 * 1 * 4 * 5) * 2 * 27 == 4320
    # Grouped Conv2d: 6 x 4 x 5 outputs, each (4 / 2 groups) x 9 taps.
    assert by_name["c2"].macs == (6 * 4 * 5) * 2 * 9 == 2160
    # Linear: 4 x 5 x 3 outputs, each 6 inputs; no bias.
    assert by_name["fc"].macs == (4 * 5 * 3) * 6 == 360
    assert by_name["fc"].bias_adds == 0 and by_name["c3"].bias_adds == 80
    assert flops.total_flops(counts) == 2 * (4320 + 2160 + 360)


def test_meta_device_gives_the_same_count(flops):
    real = flops.total_flops(flops.count_flops(Tiny(), torch.rand(1, 2, 3, 6, 7)))
    meta = flops.total_flops(flops.count_flops(Tiny().to("meta"), torch.empty(1, 2, 3, 6, 7, device="meta")))
    assert meta == real


def test_hooks_are_removed(flops):
    net = Tiny()
    flops.count_flops(net, torch.rand(1, 2, 3, 6, 7))
    assert all(not m._forward_hooks for m in net.modules())


def test_paper_network_at_32x32_matches_layer_formula(flops):
    pytest.importorskip("iimdepth.models.paper")
    counts = flops.model_flops("cnn3d2d", 32, 32)
    # Per branch: VALID 3x3x3 on the 4 px padded 40x40 input, views 9 -> 7 -> 5 -> 3 -> 1.
    maps3, hw = [3, 32, 64, 64, 128], 40
    branch = sum((9 - 2 * (i + 1)) * (hw - 2 * (i + 1)) ** 2 * 27 * maps3[i] * maps3[i + 1] for i in range(4))
    maps2 = [256, 128, 64, 32, 32, 16, 8, 1]
    pair = 32 * 32 * 9 * sum(a * b for a, b in zip(maps2, maps2[1:]))
    merge = 32 * 32 * 2  # a learned 1x1 merge (2 -> 1), absent with the mean merge
    assert sum(c.macs for c in counts) - (4 * branch + 2 * pair) in (0, merge)


def test_transposed_convolution_counts_each_input_times_its_kernel(flops):
    up = nn.ConvTranspose2d(4, 6, kernel_size=3, stride=2, groups=2)  # (1,4,5,5) -> (1,6,11,11)
    (c,) = flops.count_flops(up, torch.rand(1, 4, 5, 5))
    assert c.macs == (4 * 5 * 5) * (6 // 2) * 9 == 2700


def test_the_hooked_count_agrees_with_torch_flop_counter_on_the_paper_network(flops):
    """The hooks see every product of the paper's network: torch's aten counter finds the same total."""
    pytest.importorskip("iimdepth.models.paper")
    aten = flops.aten_flops("cnn3d2d", 32, 32)
    if aten is None:
        pytest.skip("torch.utils.flop_counter cannot run this model on meta here")
    assert aten == flops.total_flops(flops.model_flops("cnn3d2d", 32, 32))


@pytest.fixture(scope="module")
def reference():
    sys.path.insert(0, str(BENCH))
    try:
        import reference as mod

        yield mod
    finally:
        sys.path.remove(str(BENCH))


def test_positive_int_refuses_zero_and_words(reference):
    import argparse

    assert reference.positive_int("3") == 3
    for text in ("0", "-2", "two", "1.5"):
        with pytest.raises(argparse.ArgumentTypeError):
            reference.positive_int(text)


@pytest.mark.parametrize("text, words", [("{", "not JSON"), ("[1]", "not an object"),
                                         ('{"machine": {}}', "missing 'peak_fp32_flops'"),
                                         ('{"machine": {}, "peak_fp32_flops": 0, "copy_Bps": 1}', "zero peak")])
def test_a_reference_file_that_is_not_reference_pys_is_named(reference, text, words, tmp_path):
    import argparse

    p = tmp_path / "ref.json"
    p.write_text(text)
    with pytest.raises(SystemExit, match=f"--reference: {p}: .*{words}"):
        reference.get_reference(argparse.Namespace(reference=str(p)))


def test_json_output_is_checked_before_and_written_whole(reference, tmp_path, capsys):
    import argparse
    import json

    p = argparse.ArgumentParser(prog="bench")
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(SystemExit):  # below a file: refused before any measurement
        reference.check_json_arg(p, argparse.Namespace(json=str(tmp_path / "a_file" / "out.json")))
    assert "a_file" in capsys.readouterr().err
    reference.write_json(tmp_path / "out.json", {"x": 1.5})
    assert json.loads((tmp_path / "out.json").read_text()) == {"x": 1.5}
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a_file", "out.json"]  # no temporary left


def test_run_main_turns_a_user_error_into_one_line_and_exit_2(reference, capsys):
    from iimdepth.errors import InputError

    def main():
        raise InputError("--scene x: no such folder")

    assert reference.run_main(main) == 2
    assert capsys.readouterr().err.strip().endswith("error: --scene x: no such folder")
    assert reference.run_main(lambda: None) == 0


@pytest.mark.parametrize("script, args, words", [
    ("bench_decode.py", ["--size", "100", "--pitch", "53"], "holds fewer than 4x4 lenses"),
    ("bench_network.py", ["--repeat", "0"], "must be at least 1"),
    ("bench_network.py", ["--scene", "/no/such/scene"], "no such folder"),
])
def test_a_benchmark_refuses_bad_arguments_before_measuring(script, args, words):
    import subprocess

    r = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(BENCH.parent / "src")})
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert "Reference figures" not in r.stdout  # refused before the machine was measured


def test_the_reference_table_shows_both_products_and_reads_older_files(reference):
    machine = {"cpu_model": "x", "cores_visible": 2, "torch": "2", "torch_threads": 2, "torch_cpu_capability": "AVX2",
               "mkldnn": True, "numpy": "2", "flags": {"avx2": True}, "time_utc": "t", "load_average": (0, 0, 0)}
    copy = {"numpy_Bps": 1e10, "torch_Bps": 1e10, "array_MiB": 256, "eia_u8_copy_s": 0.003, "eia_u8_Bps": 1e10}
    new = {"machine": machine, "copy": copy, "matmul_fp32": {"1024": 1.2e11}, "conv1x1_fp32": {"1024": 2.4e11},
           "peak_fp32_flops": 2.4e11, "peak_fp32_source": "conv1x1", "matmul_bf16": {}}
    import re

    def row(text):  # a table's cells, padding dropped
        return re.sub(r" *\| *", "|", text)

    text = row(reference.format_reference(new))
    assert "|matmul fp32 (torch.mm)|0.120 TFLOP/s|" in text and "|1x1 conv fp32 (oneDNN)|0.240 TFLOP/s|" in text
    assert "|fp32 peak|0.240 TFLOP/s|the better of the two (conv1x1)|" in text
    old = {"machine": machine, "copy": copy, "matmul_fp32": {"1024": 1.2e11}, "peak_fp32_flops": 1.2e11,
           "matmul_bf16": {}}
    assert "|matmul fp32 peak|0.120 TFLOP/s|" in row(reference.format_reference(old))
