"""Batches on Dask: a LocalCluster of 2 worker processes and an existing cluster by its tcp:// address
(loopback only), with the process pool's semantics: finished captures skipped, failures per capture,
one lattice fit per worker for a shared white frame, exit codes."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")

from click.testing import CliRunner  # noqa: E402

from iimdepth.cli import cli  # noqa: E402
from iimdepth.batch import check_scheduler, run_batch  # noqa: E402
from iimdepth.errors import InputError  # noqa: E402
from iimdepth.pipeline import RunSettings, is_finished  # noqa: E402
from test_pipeline import _eia_series  # noqa: E402

SETTINGS = RunSettings(method="cost-volume", method_options={"n_labels": 21}, render_size=64, densify_levels=1,
                       progress=False)


@pytest.fixture(scope="module")
def series(tmp_path_factory) -> Path:
    """Three raw EIA images sharing one white and one dark frame (copies of one simulated capture: the
    batch semantics do not depend on the specimen), and one broken image."""
    import shutil

    root = _eia_series(tmp_path_factory.mktemp("dask") / "series", (11,))
    for seed in (12, 13):
        shutil.copy(root / "eia11.png", root / f"eia{seed}.png")
    (root / "eia99.png").write_bytes(b"\x89PNG\r\n\x1a\n not an image")
    return root


def test_scheduler_names():
    good = ("processes", "dask", "tcp://10.0.0.5:8786", "tcp://node-3.lab:8786", "tcp://[::1]:8786")
    assert [check_scheduler(s) for s in good] == list(good)  # accepted, and returned as given
    # these passed and then raised inside Dask (audit 2026-12-23): a port that is no number, a broken IPv6
    # address, protocols the command line cannot configure
    for bad in ("threads", "dask://x", "tcp://", "localhost:8786", "tcp://host:abc", "tcp://[::1", "tcp://h:0",
                "tcp://h:70000", "inproc://x", "tls://node:8786"):
        with pytest.raises(InputError, match="scheduler must be"):
            check_scheduler(bad)


@pytest.mark.slow
def test_local_cluster_batch(series, tmp_path):
    out = tmp_path / "out"
    summary = run_batch(series, out, SETTINGS, workers=2, scheduler="dask")
    assert [Path(r["input"]).name for r in summary["complete"]] == ["eia11.png", "eia12.png", "eia13.png"]
    assert [Path(r["input"]).name for r in summary["failed"]] == ["eia99.png"]
    assert summary["failed"][0]["error"].startswith("input error: ")
    assert all(is_finished(out / f"eia{s}") for s in (11, 12, 13))
    # the shared white frame's lattice: fitted at most once in each worker process, reused after that
    fits = Counter(r["worker"] for r in summary["complete"] if r["lattice_fit"] == "fitted")
    assert len({r["worker"] for r in summary["complete"] + summary["failed"]}) <= 2
    assert all(n == 1 for n in fits.values()) and len(fits) <= 2
    assert sum(r["lattice_fit"] == "reused" for r in summary["complete"]) >= 1
    assert json.loads((out / "batch.json").read_text())["failed"][0]["input"].endswith("eia99.png")


@pytest.mark.slow
def test_cli_on_an_existing_cluster_by_address(series, tmp_path, monkeypatch):
    """`--scheduler tcp://HOST:PORT`: a running cluster (one in-process worker thread, loopback)."""
    from iimdepth import batch

    args = ["run", str(series), "--method", "cost-volume", "-o", "n_labels=21", "--render-size", "64",
            "--densify-levels", "1", "--quiet"]
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        r = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "out"), "--scheduler", address])
        assert r.exit_code == 1, r.output  # one capture failed
        assert "3 complete, 0 skipped, 1 failed" in r.output and "FAILED" in r.output
        r = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "out"), "--scheduler", address])
        assert r.exit_code == 1 and "0 complete, 3 skipped, 1 failed" in r.output
    monkeypatch.setattr(batch, "CONNECT_TIMEOUT", "1s")
    r = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "o2"), "--scheduler", address])
    assert r.exit_code == 2 and "cannot reach the Dask scheduler at tcp://127.0.0.1:" in r.output
    # a scheduler without workers took the tasks and the batch waited forever (audit 2026-12-23)
    with distributed.LocalCluster(n_workers=0, processes=False, protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as empty:
        r = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "o4"), "--scheduler", empty.scheduler_address])
        assert r.exit_code == 2 and "has no workers (waited 1s)" in r.output, r.output
        assert not (tmp_path / "o4").exists()
    r = CliRunner().invoke(cli, ["run", str(series / "eia11.png"), "--out", str(tmp_path / "o3"), "--scheduler", "dask"])
    assert r.exit_code == 2 and "applies to a folder of inputs" in r.output
