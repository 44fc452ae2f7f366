"""Input digests: equal for equal values, different for any change."""

from __future__ import annotations

import hypothesis.extra.numpy as hnp
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from ballpit.config import Config
from ballpit.log import types as t
from ballpit.log.digest import digest


@given(arr=hnp.arrays(st.sampled_from([np.float32, np.float64, np.int32, np.uint8]), hnp.array_shapes(min_dims=1, max_dims=3, max_side=5)))
def test_equal_values_equal_digests(arr):
    assert digest(t.Tensor("x", arr)) == digest(t.Tensor("x", arr.copy()))


def test_any_change_changes_the_digest():
    base = t.PointCloud(np.zeros((4, 3), np.float32))
    variants = [
        t.PointCloud(np.zeros((4, 3), np.float64)),  # dtype
        t.PointCloud(np.zeros((3, 4), np.float32)),  # shape
        t.PointCloud(np.eye(4, 3, dtype=np.float32)),  # values
        t.PointCloud(np.zeros((4, 3), np.float32), frame_id="camera/left"),  # a field
    ]
    digests = {digest(v) for v in variants} | {digest(base)}
    assert len(digests) == len(variants) + 1
    assert digest({"seed": 1, "config": Config()}) != digest({"seed": 2, "config": Config()})
    assert digest({"config": Config()}) != digest({"config": Config().override(["world.num_balls=2"])})
    assert digest(0.1) != digest(float(np.nextafter(0.1, 1.0)))  # one ulp counts
    assert digest([1, 2]) != digest([[1, 2]])


def test_stamps_do_not_count():
    assert digest(t.Tensor("x", np.zeros(2), stamp=1 / 3)) == digest(t.Tensor("x", np.zeros(2), stamp=0.3333333333))
