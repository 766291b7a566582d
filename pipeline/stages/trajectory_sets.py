"""CoverNet's fixed trajectory sets, built from the training split's futures (Phan-Minh et al., 2020).

A set at epsilon covers the training futures: every future lies within epsilon of some member,
distance being the maximum over the 12 points of the pointwise L2 distance (in the agent frame).
The members are chosen by the CoverNet paper's greedy set cover over the futures themselves: take the
future that covers the most still-uncovered ones, until none is left. The greedy is run lazily
(a future's gain only shrinks, so a stale gain is an upper bound: re-evaluate the top of the heap and
take it when it still beats the next stale one), which gives the eager greedy's set
(ties to the lowest index).

Neighbours within epsilon are computed only in a band of a sort by the last point's x (the max
distance bounds |dx| at every point) and kept as packed bits (128 MB for 32k futures), so each
re-evaluation is a popcount of one row (`make bench` times 32k futures).

Files are the published format: a pickled list of [12, 2] lists (agent frame, m), with a JSON
sidecar saying what they were built from.
"""

from __future__ import annotations

import heapq
import json
import pickle
import time

import numpy as np

from capsprep.pipeline.geometry import to_agent
from capsprep.pipeline.store import layout, location
from capsprep.pipeline.store.readers import open_store, read_rows

EPSILONS = (8.0, 4.0, 2.0)  # the CoverNet paper's (and the Dulian & Murray Table II's) sets


_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.int64)


def adjacency(futures: np.ndarray, epsilon: float, block: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(order, bits): futures sorted by their last point's x, and bits [N, ceil(N/8)] uint8 whose row i
    has bit j set when sorted futures i and j are within epsilon (max over points of the pointwise L2).

    Only the band of columns whose last x lies within epsilon of a block's is computed: the max
    distance bounds |dx| at every point. Packed bits keep 32k futures in 128 MB.
    """
    order = np.argsort(futures[:, -1, 0], kind="stable")
    f = np.ascontiguousarray(futures[order], np.float64)
    key = f[:, -1, 0]
    lo = np.searchsorted(key, key - epsilon, "left")
    hi = np.searchsorted(key, key + epsilon, "right")
    n, eps2 = len(f), epsilon * epsilon
    bits = np.zeros((n, (n + 7) // 8), np.uint8)
    for start in range(0, n, block):
        stop = min(n, start + block)
        c0, c1 = lo[start], hi[stop - 1]
        a, b = f[start:stop], f[c0:c1]
        d2 = np.zeros((stop - start, c1 - c0))
        for t in range(f.shape[1]):  # running max over the points, one [block, band] plane at a time
            dx = a[:, None, t, 0] - b[None, :, t, 0]
            dy = a[:, None, t, 1] - b[None, :, t, 1]
            np.maximum(d2, dx * dx + dy * dy, out=d2)
        row = np.zeros((stop - start, n), bool)
        row[:, c0:c1] = d2 <= eps2
        bits[start:stop] = np.packbits(row, axis=1)
    return order, bits


def greedy_cover(futures: np.ndarray, epsilon: float) -> np.ndarray:
    """Indices into `futures` [N, F, 2] of the greedy set cover at `epsilon` (in the order chosen)."""
    if epsilon <= 0:
        raise ValueError(f"epsilon must be > 0, got {epsilon}")
    order, bits = adjacency(np.asarray(futures), epsilon)
    n = len(order)
    uncovered = np.packbits(np.ones(n, bool))
    gains = _POPCOUNT[bits].sum(1)
    # (-gain, index in `futures`, position in the sort): ties go to the lowest index, as an eager argmax's
    heap = list(zip((-gains).tolist(), order.tolist(), range(n)))
    heapq.heapify(heap)
    chosen, left = [], n
    while left:
        _, orig, i = heapq.heappop(heap)
        gain = int(_POPCOUNT[bits[i] & uncovered].sum())
        if gain == 0:
            continue
        if heap and (-gain, orig) > heap[0][:2]:  # another may now cover more: re-queue with the true gain
            heapq.heappush(heap, (-gain, orig, i))
            continue
        chosen.append(i)
        uncovered &= ~bits[i]
        left -= gain
    return order[np.array(chosen, np.int64)]


def coverage(futures: np.ndarray, members: np.ndarray) -> np.ndarray:
    """For each future, its distance to the nearest member (max over points of the pointwise L2)."""
    futures = np.asarray(futures, np.float64)
    best = np.full(len(futures), np.inf)
    for lo in range(0, len(members), 256):
        d = np.sqrt(((futures[:, None] - members[None, lo:lo + 256]) ** 2).sum(-1)).max(-1)
        best = np.minimum(best, d.min(1))
    return best


def training_futures(out, split: str = "train") -> tuple[np.ndarray, dict]:
    """The unflagged futures of `split`'s render store in the agent frame [N, F, 2], and their provenance."""
    grp, index = open_store(out, split)
    ok = index.map_ok.to_numpy()
    n = len(index)
    target, origin = read_rows(grp, "target", 0, n)[ok], read_rows(grp, "origin", 0, n)[ok]
    return to_agent(target.astype(np.float64), origin[:, 2]), {"split": split, "store_id": grp.attrs["store_id"],
                                                                "futures": int(ok.sum())}


def build_sets(out, epsilons=EPSILONS, split: str = "train", overwrite: bool = False,
               progress: bool = True) -> list[dict]:
    """Write OUT/trajectory_sets/epsilon_<e>.pkl (+ .json) for each epsilon; an up-to-date set is kept."""
    futures, source = training_futures(out, split)
    done = []
    for eps in epsilons:
        path = layout.trajectory_set(out, eps)
        side = location.with_suffix(path, ".json")
        if location.is_file(side) and location.is_file(path) and not overwrite:
            meta = json.loads(location.read_text(side))
            if {k: meta.get(k) for k in source} == source:
                done.append({**meta, "path": path, "written": False})
                continue
        t0 = time.perf_counter()
        members = futures[greedy_cover(futures, eps)]
        meta = {**source, "epsilon": eps, "size": len(members), "seconds": round(time.perf_counter() - t0, 2),
                "distance": "max over the points of the pointwise L2, agent frame (+y ahead, +x right)"}
        location.put_bytes(path, pickle.dumps([m.tolist() for m in members]))
        location.put_bytes(side, json.dumps(meta, indent=2).encode())  # last: the pair is complete when it exists
        done.append({**meta, "path": path, "written": True})
        if progress:
            print(f"trajectory set epsilon {eps:g} m: {len(members)} trajectories covering {len(futures)} "
                  f"futures of {split} ({meta['seconds']:.1f} s) -> {path}", flush=True)
    return done


