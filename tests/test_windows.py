"""Training windows: valid starts, shapes, determinism, save/restore, short sequences skipped."""

from __future__ import annotations

import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bodiff_jax.data.windows import WindowSampler, sequence_window_counts, window_starts


def fake_split(lengths, seed=0):
    """A PreparedSplit stand-in whose row r holds the value r in every feature."""
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    total = int(offsets[-1])
    row = np.arange(total, dtype=np.float32)
    return types.SimpleNamespace(
        offsets=offsets,
        x0=np.broadcast_to(row[:, None, None], (total, 22, 6)).copy(),
        sparse=np.broadcast_to(row[:, None], (total, 54)).copy(),
        positions=np.broadcast_to(row[:, None, None], (total, 22, 3)).copy(),
    )


def test_window_starts_small():
    offsets = np.array([0, 5, 7, 13])  # lengths 5, 2, 6
    np.testing.assert_array_equal(window_starts(offsets, 3), [0, 1, 2, 7, 8, 9, 10])
    np.testing.assert_array_equal(window_starts(offsets, 6), [7])
    assert window_starts(offsets, 7).size == 0
    np.testing.assert_array_equal(sequence_window_counts(offsets, 3), [3, 0, 4])


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(0, 30), min_size=1, max_size=8), st.integers(1, 12))
def test_window_starts_match_loop(lengths, window):
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    want = [a + s for a, n in zip(offsets[:-1], lengths) for s in range(n - window + 1)]
    np.testing.assert_array_equal(window_starts(offsets, window), np.asarray(want, np.int64))


@pytest.mark.parametrize("mode", ["sequence", "frame"])
def test_shapes_and_windows_stay_inside_sequences(mode):
    lengths = [50, 10, 41, 40, 90]  # 10 and 40 frames: shorter than the window, skipped
    split = fake_split(lengths)
    s = WindowSampler(
        split, window=41, batch_size=64, seed=3, mode=mode, fields=("x0", "sparse", "positions")
    )
    assert s.num_sequences == 3 and s.num_windows == 10 + 1 + 50
    seen = set()
    for _ in range(20):
        x0, sparse, pos = s.next()
        assert x0.shape == (64, 41, 22, 6) and sparse.shape == (64, 41, 54)
        assert pos.shape == (64, 41, 22, 3)
        assert x0.dtype == sparse.dtype == np.float32
        rows = sparse[:, :, 0].astype(np.int64)  # row ids (exact in float32 below 2**24)
        np.testing.assert_array_equal(rows, rows[:, :1] + np.arange(41))  # consecutive
        np.testing.assert_array_equal(x0[:, :, 5, 2], sparse[:, :, 0])  # same rows everywhere
        seq = np.searchsorted(split.offsets, rows[:, 0], side="right") - 1
        assert np.all(rows[:, -1] < split.offsets[seq + 1])  # never crosses a boundary
        assert not np.isin(seq, [1, 3]).any()
        seen.update(rows[:, 0].tolist())
    assert seen == set(window_starts(split.offsets, 41).tolist())  # all starts reachable


def test_sequence_mode_is_uniform_over_sequences():
    split = fake_split([41, 400])  # 1 start vs 360 starts
    s = WindowSampler(split, window=41, batch_size=4000, seed=0)
    first = s.next()[1][:, 0, 0]
    share = np.mean(first == 0.0)
    # sequence-uniform: P(first sequence) = 1/2; 4000 draws, 5 sigma = 0.04
    assert abs(share - 0.5) < 0.04
    f = WindowSampler(split, window=41, batch_size=4000, seed=0, mode="frame")
    assert np.mean(f.next()[1][:, 0, 0] == 0.0) < 0.01  # 1/361 expected


def test_deterministic_and_restore():
    split = fake_split([60, 70, 45])
    a = WindowSampler(split, window=41, batch_size=8, seed=7)
    b = WindowSampler(split, window=41, batch_size=8, seed=7)
    c = WindowSampler(split, window=41, batch_size=8, seed=8)
    batches = [a.next() for _ in range(5)]
    for got, want in zip((b.next() for _ in range(5)), batches):
        np.testing.assert_array_equal(got[0], want[0])
    assert not np.array_equal(c.next()[1], batches[0][1])
    state = a.state()
    assert state == {"seed": 7, "batch_index": 5}
    cont = [a.next()[1] for _ in range(3)]
    r = WindowSampler(split, window=41, batch_size=8, seed=7)
    r.restore({k: np.asarray(v) for k, v in state.items()})  # as a checkpoint gives it back
    for want in cont:
        np.testing.assert_array_equal(r.next()[1], want)
    np.testing.assert_array_equal(r.batch(2)[1], batches[2][1])  # any batch, recomputed
    with pytest.raises(ValueError, match="seed"):
        r.restore({"seed": 1, "batch_index": 0})


@pytest.mark.parametrize("mode", ["sequence", "frame"])
def test_shards_split_the_global_batch_whatever_the_count(mode):
    split = fake_split([60, 70, 45, 90])
    whole = WindowSampler(split, window=41, batch_size=12, seed=5, mode=mode)
    for count in (2, 3, 4):
        shares = [WindowSampler(split, window=41, batch_size=12, seed=5, mode=mode,
                                shard=(i, count)) for i in range(count)]
        for k in (0, 3):
            for f in range(2):  # x0, sparse
                joined = np.concatenate([s.batch(k)[f] for s in shares])
                np.testing.assert_array_equal(joined, whole.batch(k)[f])
        assert shares[0].batch(0)[0].shape[0] == 12 // count
        assert shares[-1].state() == whole.state()  # the state is (seed, batch index)
    with pytest.raises(ValueError, match="equal shares"):
        WindowSampler(split, window=41, batch_size=12, seed=5, shard=(0, 5))
    with pytest.raises(ValueError, match="shard"):
        WindowSampler(split, window=41, batch_size=12, seed=5, shard=(2, 2))


def test_no_window_is_a_clear_error():
    with pytest.raises(ValueError, match="no sequence .* 41 frames .*longest 40"):
        WindowSampler(fake_split([40, 12]), window=41, batch_size=2, seed=0)
    with pytest.raises(ValueError, match="fields"):
        WindowSampler(fake_split([50]), batch_size=2, seed=0, fields=("x1",))


def test_memmapped_split(tmp_path):
    split = fake_split([50, 60])
    for f in ("x0", "sparse"):
        np.save(tmp_path / f"{f}.npy", getattr(split, f))
        setattr(split, f, np.load(tmp_path / f"{f}.npy", mmap_mode="r"))
    want = WindowSampler(fake_split([50, 60]), batch_size=5, seed=1).next()
    got = WindowSampler(split, batch_size=5, seed=1).next()
    assert type(got[0]) is np.ndarray
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
