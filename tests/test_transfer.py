"""How a batch crosses from a DataLoader worker to the main process (`train/data/transfer.py`): small arrays by
value, binary layers bit-packed, and the main process gets the same tensors, bit for bit."""

from __future__ import annotations

from multiprocessing.reduction import ForkingPickler

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, IterableDataset

from capsprep import StoreDataset
from capsprep.train.data import transfer
from capsprep.train.data.stream import ShardStream, load_split, loader


def _crossed(obj):
    """What the main process unpickles of what a worker's queue pickled (torch's reducers registered)."""
    import torch.multiprocessing  # noqa: F401 - registers the tensor reducers, as a DataLoader worker has them

    return ForkingPickler.loads(ForkingPickler.dumps(obj))


def _layers(seed=0, shape=(4, 5, 7, 64, 64)) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy((rng.random(shape) > 0.8).astype(np.uint8) * transfer.INSIDE)


def test_in_the_main_process_nothing_is_wrapped():
    t, small = _layers(), torch.zeros(3)
    assert transfer.for_main(t, pixels=True) is t and transfer.for_main(small) is small


def test_binary_layers_cross_packed_eight_pixels_a_byte_and_unpack_to_the_same_tensor():
    t = _layers()
    p = transfer.Packed(t.numpy())
    assert p.bits.nbytes == t.numel() // 8
    back = _crossed(p)
    assert isinstance(back, torch.Tensor) and back.dtype == torch.uint8 and torch.equal(back, t)


def test_a_small_array_crosses_by_value_as_a_tensor():
    s = torch.randn(32, 5, 5)
    back = _crossed(transfer.ByValue(s.numpy()))
    assert isinstance(back, torch.Tensor) and torch.equal(back, s)


def test_pixels_that_are_not_binary_are_never_packed():
    rgb = _layers().clone()
    rgb[0, 0, 0, 0, 0] = 128  # one anti-aliased pixel
    assert not transfer.binary(rgb.numpy()) and transfer.binary(_layers().numpy())


def test_packed_bytes_of_the_wrong_size_are_refused():
    with pytest.raises(ValueError, match="do not hold layers"):
        transfer.unpack(np.zeros(3, np.uint8), (4, 64, 64))


class _InWorker(IterableDataset):
    """Yields what `for_main` makes of a binary, a non-binary, a small and a big tensor inside a worker."""

    def __iter__(self):
        grey = _layers(shape=(32, 5, 7, 64, 64)).clone()  # a batch's worth, over BY_VALUE_BYTES
        grey[0, 0, 0, 0, 0] = 7
        big = torch.zeros(transfer.BY_VALUE_BYTES // 4 + 1)
        yield [type(transfer.for_main(t, pixels=p)).__name__
               for t, p in ((_layers(), True), (grey, True), (torch.zeros(8), False), (big, False))]


def test_in_a_worker_binary_layers_are_packed_small_arrays_by_value_the_rest_as_tensors():
    got = next(iter(DataLoader(_InWorker(), batch_size=None, num_workers=1)))
    assert got == ["Packed", "Tensor", "ByValue", "Tensor"]


def test_the_public_loader_gives_the_same_batches_at_two_workers_as_at_none(stores):
    ds = StoreDataset(stores, "val", seed=5, batch_size=16)
    none = list(DataLoader(ds, batch_size=16, num_workers=0, collate_fn=StoreDataset.collate))
    two = list(DataLoader(ds, batch_size=16, num_workers=2, collate_fn=StoreDataset.collate))
    assert sorted(int(r) for b in none for r in b.rows) == sorted(int(r) for b in two for r in b.rows)
    by_row = {int(r): (b.layers[i], b.states[i], b.target[i]) for b in none for i, r in enumerate(b.rows)}
    for b in two:
        assert b.layers.dtype == torch.uint8 and b.states.dtype == torch.float32 and b.rows.dtype == torch.int64
        for i, r in enumerate(b.rows):
            layers, states, target = by_row[int(r)]
            assert torch.equal(b.layers[i], layers) and torch.equal(b.states[i], states)
            assert torch.equal(b.target[i], target)


def test_the_trainers_loader_gives_the_same_samples_at_two_workers_as_at_none(stores):
    data = load_split(stores, "val")
    got = {}
    for workers in (0, 2):
        got[workers] = {int(r): (layers[i], states[i], target[i]) for r_, layers, states, target in
                        loader(ShardStream(data, seed=2), 16, workers) for i, r in enumerate(r_)}
    assert got[0].keys() == got[2].keys()
    assert all(all(torch.equal(a, b) for a, b in zip(got[0][k], got[2][k], strict=True)) for k in got[0])
