"""[ours] Rotation / mirror augmentation: the transformed sample is the sample of a transformed world."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from shapely.affinity import rotate, scale
from shapely.geometry import Polygon

from capsprep.pipeline.maps.raster import centre_index
from capsprep.train.data import augment

EXTENT, PPM, PX = 10.0, 3.0, 64


def _chunk(polys, yaw, lw=(4.6, 1.9)):
    from capsprep.pipeline.maps.raster import render_chunk

    rings = [[[np.asarray(p.exterior.coords)[:-1]] for p in polys]]
    return render_chunk(rings, (0.0, 0.0), yaw, lw, EXTENT, PPM, PX)


def _iou(a, b):
    a, b = a > 0, b > 0
    return (a & b).sum() / max((a | b).sum(), 1)


def _world(seed):
    rng = np.random.default_rng(seed)
    return [Polygon(rng.uniform(-12, 12, size=(3, 2))).convex_hull.buffer(1.0) for _ in range(4)]


def _transformed(polys, yaw, element):
    """The world under group element `element`: k x 90 deg (element % 4) after a mirror (element >= 4)."""
    k, mirror = element % 4, element >= 4
    if mirror:
        polys, yaw = [scale(p, -1, 1, origin=(0, 0)) for p in polys], math.pi - yaw
    return [rotate(p, 90 * k, origin=(0, 0)) for p in polys], yaw + k * math.pi / 2


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 1000), st.integers(0, 7), st.floats(-math.pi, math.pi))
@example(seed=170, element=5, yaw=0.0)  # the closest call seen: IoU 0.924 with its own world's chunk
def test_augmented_layers_are_the_layers_of_the_transformed_world(seed, element, yaw):
    polys = _world(seed)
    layers = _chunk(polys, yaw)[None]
    aug, _, _ = augment.apply(element, layers, np.zeros((1, 5), np.float32), np.zeros((12, 2), np.float32),
                              centre=centre_index(EXTENT, PPM, PX))
    expected = [_chunk(*_transformed(polys, yaw, e)) for e in range(8)]
    ious = [_iou(aug[0, 0], x[0]) for x in expected]
    # The nearest-neighbour resize (60 -> 64 px) repeats every 15th row and column, which no
    # rotation maps onto itself, so edges may move by a pixel (IoU >= 0.92 measured); another group
    # element can look alike in a near-symmetric world (up to 0.915), but never as alike: of the
    # eight worlds, the transformed one matches best (by >= 0.15 in 650 measured cases).
    assert ious[element] > 0.9 and ious[element] == max(ious), ious
    assert _iou(aug[0, 1], expected[element][1]) > 0.8  # a 14 x 6 px box: one edge pixel row is ~15 % of it


def _sample(rng):
    yaw = np.cumsum(rng.normal(0, 0.1, 5)) + rng.uniform(-math.pi, math.pi)
    speed = rng.uniform(1, 15, 5)
    v = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], 1)
    a = rng.normal(0, 1, (5, 2))
    target = np.cumsum(rng.normal(0, 1, (12, 2)) + v[-1] * 0.5, axis=0)
    states = np.concatenate([v, a, yaw[:, None]], 1).astype(np.float32)
    return np.zeros((5, 5, 4, 4), np.uint8), states, target.astype(np.float32)


@pytest.mark.parametrize("element", range(8))
def test_states_and_target_move_with_the_same_rotation_or_mirror(element):
    rng = np.random.default_rng(element)
    layers, states, target = _sample(rng)
    _, s2, t2 = augment.apply(element, layers, states, target)
    v, a, yaw = states[:, :2], states[:, 2:4], states[:, 4]
    v2, a2, yaw2 = s2[:, :2], s2[:, 2:4], s2[:, 4]
    # lengths and dot products are kept; the cross product flips sign only under a mirror
    np.testing.assert_allclose(np.linalg.norm(v2, axis=1), np.linalg.norm(v, axis=1), rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(t2, axis=1), np.linalg.norm(target, axis=1), rtol=1e-5)
    np.testing.assert_allclose(v2[-1] @ t2[-1], v[-1] @ target[-1], rtol=1e-4)
    np.testing.assert_allclose((a2 * v2).sum(1), (a * v).sum(1), rtol=1e-4, atol=1e-4)
    cross = lambda p, q: p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]  # noqa: E731
    sign = -1 if element >= 4 else 1
    np.testing.assert_allclose(cross(v2[-1], t2[-1]), sign * cross(v[-1], target[-1]), rtol=1e-4, atol=1e-3)
    # the heading still points along the velocity, and the current yaw stays in [-pi, pi)
    heading_err = np.angle(np.exp(1j * (yaw2 - np.arctan2(v2[:, 1], v2[:, 0]))))
    np.testing.assert_allclose(heading_err, 0, atol=1e-4)
    assert -math.pi <= yaw2[-1] < math.pi
    np.testing.assert_allclose(np.diff(yaw2), sign * np.diff(yaw), atol=1e-5)  # yaw rates keep (or flip) sign


def test_identity_element_changes_nothing():
    layers, states, target = _sample(np.random.default_rng(0))
    layers = np.random.default_rng(1).integers(0, 2, layers.shape).astype(np.uint8) * 255
    l2, s2, t2 = augment.apply(0, layers, states, target)
    assert np.array_equal(l2, layers) and np.allclose(s2, states) and np.allclose(t2, target)


def test_unknown_element_is_refused():
    with pytest.raises(ValueError, match="0..7"):
        augment.apply(8, *_sample(np.random.default_rng(0)))


@pytest.mark.parametrize("group, mirrors", [("rotations", False), ("d4", True)])
def test_a_stream_draws_only_its_groups_elements(rendered, group, mirrors):
    """"rotations" never mirrors (one side of the road stays that side); "d4" does. A rotation keeps
    the target's handedness: its cross product with the velocity keeps its sign; a mirror flips it."""
    from capsprep.train.data.stream import ShardStream, load_split

    data = load_split(rendered, "mini_val")
    plain = {int(r): y for r, _, _, y in ShardStream(data, shuffle=False, buffer=0)}
    flips = kept = 0
    for epoch in range(3):
        stream = ShardStream(data, shuffle=False, buffer=0, augment=group)
        stream.set_epoch(epoch)
        for r, _, _, y in stream:
            y0 = plain[int(r)]
            norms_equal = np.allclose(np.linalg.norm(y.numpy(), axis=-1), np.linalg.norm(y0.numpy(), axis=-1),
                                      atol=1e-4)
            assert norms_equal
            # the signed area swept by the future (shoelace): a rotation keeps it, a mirror negates it
            area = lambda t: float(np.sum(t[:-1, 0] * t[1:, 1] - t[1:, 0] * t[:-1, 1]))  # noqa: E731
            a, a0 = area(y.numpy().astype(np.float64)), area(y0.numpy().astype(np.float64))
            if abs(a0) > 1.0:
                flips += np.sign(a) != np.sign(a0)
                kept += np.sign(a) == np.sign(a0)
    assert kept > 0 and (flips > 0) == mirrors


def test_an_unknown_group_is_refused(rendered):
    from capsprep.pipeline.errors import CapsprepError
    from capsprep.train.data.stream import ShardStream, load_split

    with pytest.raises(CapsprepError, match="augmentation group must be one of"):
        ShardStream(load_split(rendered, "mini_val"), augment="c4")
