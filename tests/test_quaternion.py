"""`ballpit.log.quaternion` against SciPy's `Rotation`, bit for bit (what the logs' digests rely on)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ballpit.log import quaternion
from ballpit.log.types import Pose

component = st.floats(-10.0, 10.0, allow_nan=False)
quat = st.tuples(component, component, component, component).filter(lambda q: sum(v * v for v in q) > 1e-6)


def _bits(values) -> bytes:
    return np.asarray(values, dtype=np.float64).tobytes()


@settings(max_examples=300, deadline=None)
@given(quat, quat, st.tuples(component, component, component))
def test_same_bits_as_scipy(p, q, v):
    rp, rq = Rotation.from_quat(p), Rotation.from_quat(q)
    up, uq = quaternion.normalised(p), quaternion.normalised(q)
    assert _bits(up) == _bits(rp.as_quat())
    assert _bits(quaternion.multiply(up, uq)) == _bits((rp * rq).as_quat())
    assert _bits(quaternion.matrix(up)) == _bits(rp.as_matrix())
    assert _bits(quaternion.matrix(up) @ np.array(v)) == _bits(rp.apply(v))
    assert _bits(Pose(np.zeros(3), np.array(p)).matrix()[:3, :3]) == _bits(rp.as_matrix())


def test_random_rotations_too():
    rotations = Rotation.random(2000, random_state=7)
    others = Rotation.random(2000, random_state=8)
    for r, o in zip(rotations, others, strict=True):
        assert _bits(quaternion.multiply(tuple(r.as_quat()), tuple(o.as_quat()))) == _bits((r * o).as_quat())


def test_zero_quaternion_is_refused():
    with pytest.raises(ValueError, match="zero norm"):
        quaternion.normalised((0.0, 0.0, 0.0, 0.0))
