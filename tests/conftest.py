"""Shared fixtures. Real data is read from ../shared/data (never copied into the repository)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = (REPO / ".." / "shared" / "data").resolve()
ANTINOUS = SHARED_DATA / "hci" / "antinous"
ANTLEG = SHARED_DATA / "lfm" / "antleg"


def pytest_collection_modifyitems(config, items):
    """Tests marked ``bf16`` need bf16 kernels (`iimdepth.compute.bf16_kernels`); elsewhere they skip,
    with the reason (an AVX2-only CPU, ``IIMDEPTH_FP32``, ``ONEDNN_MAX_CPU_ISA``)."""
    marked = [item for item in items if item.get_closest_marker("bf16")]
    if not marked:
        return
    import torch

    from iimdepth.compute import bf16_kernels, why_not_bf16

    cpu = torch.device("cpu")
    if bf16_kernels(cpu):
        return
    skip = pytest.mark.skip(reason=f"needs bf16 kernels: {why_not_bf16(cpu)}")
    for item in marked:
        item.add_marker(skip)


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    return path


@pytest.fixture(scope="session")
def antinous_dir() -> Path:
    return _need(ANTINOUS)


@pytest.fixture(scope="session")
def antleg_dir() -> Path:
    return _need(ANTLEG)


@pytest.fixture(scope="session")
def antinous(antinous_dir):
    """The HCI scene antinous as a LightField (read once per session; do not modify its arrays)."""
    from iimdepth.io.hci import read_hci

    return read_hci(antinous_dir)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
