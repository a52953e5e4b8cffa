"""iimdepth.threads: ordered results, bounded look-ahead, errors raised; stages threaded through it give
the same numbers as in one thread."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from iimdepth.threads import for_row_chunks, ordered_map, per_thread


def test_ordered_map_keeps_the_order_of_the_items():
    def slow_first(x):  # the first item finishes last
        time.sleep(0.05 if x == 0 else 0.0)
        return x * x

    assert list(ordered_map(slow_first, range(7), workers=3)) == [x * x for x in range(7)]
    assert list(ordered_map(slow_first, range(7), workers=1)) == [x * x for x in range(7)]
    assert list(ordered_map(slow_first, [], workers=2)) == []


def test_ordered_map_looks_ahead_at_most_ahead_times_workers():
    started = []
    lock = threading.Lock()

    def job(x):
        with lock:
            started.append(x)
        return x

    gen = ordered_map(job, range(100), workers=2, ahead=2)
    first = next(gen)
    time.sleep(0.05)
    assert first == 0
    assert len(started) <= 5  # 4 submitted at the start, one refilled after the first result
    gen.close()  # stopping early leaves the rest unstarted
    assert len(started) < 10


def test_ordered_map_raises_the_workers_error():
    def job(x):
        if x == 3:
            raise ValueError("bad item 3")
        return x

    with pytest.raises(ValueError, match="bad item 3"):
        list(ordered_map(job, range(10), workers=2))


def test_for_row_chunks_covers_every_row_once():
    rows = for_row_chunks(10, lambda a, b: list(range(a, b)), workers=3)
    assert sum(rows, []) == list(range(10))


def test_per_thread_makes_one_object_per_thread():
    made = []
    get = per_thread(lambda: made.append(object()) or made[-1])
    mine = get()
    assert get() is mine  # made once in this thread
    others = list(ordered_map(lambda _: id(get()), range(8), workers=2))
    assert len(made) >= 2 and len(made) <= 3  # this thread's and at most two workers'
    assert id(mine) not in others


@pytest.fixture(scope="module")
def scene():
    from iimdepth.synth import generate

    return generate(5, size=64, views=9)


@pytest.mark.parametrize("residual", [False, True])
def test_cost_slices_in_threads_equal_one_thread(scene, monkeypatch, residual):
    """The cost volume's labels computed in two threads are the one-thread slices bit for bit (plain and
    residual volumes, the guided filter of each thread its own)."""
    import iimdepth.classical.cost_volume as cvm

    cv = cvm.StarCostVolume(n_labels=15, disparity_range=(-2.0, 2.0))
    base = scene.disparity.astype(np.float32) + 0.1 if residual else None
    labels = np.linspace(-0.3, 0.3, 7) if residual else cv.labels
    real = cvm.ordered_map
    # two threads whatever OpenCV's thread setting here (on one core the default would be one thread)
    monkeypatch.setattr(cvm, "ordered_map", lambda fn, items, **kw: real(fn, items, workers=2))
    threaded = cv.cost_volume(scene, base=base, labels=labels)
    monkeypatch.setattr(cvm, "ordered_map", lambda fn, items, **kw: real(fn, items, workers=1))
    single = cv.cost_volume(scene, base=base, labels=labels)
    assert threaded.shape == (labels.size, 64, 64)
    np.testing.assert_array_equal(threaded, single)


def test_cost_slices_skip_the_labels_not_needed(scene):
    from iimdepth.classical.cost_volume import StarCostVolume

    cv = StarCostVolume(n_labels=9, disparity_range=(-2.0, 2.0))
    got = [i for i, _ in cv.cost_slices(scene, cv.labels, needed=lambda j: j % 3 == 0)]
    assert got == [0, 3, 6]
