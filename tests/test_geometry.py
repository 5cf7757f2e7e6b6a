import numpy as np
import pytest

from sah_cli.geometry import (
    arc_length,
    box_corners,
    boxes_overlap,
    offset_polyline,
    project_points,
    resample_polyline,
    smoothstep5,
    to_global,
    to_local,
    wrap_angle,
)


def test_wrap_angle_range_and_values():
    a = np.array([0.0, np.pi / 2, 3 * np.pi, -3 * np.pi, 7.0])
    w = wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))


def test_local_global_round_trip():
    rng = np.random.default_rng(0)
    origin = np.array([10.0, -5.0, 0.7])
    poses = rng.normal(size=(20, 3)) * 10
    back = to_global(to_local(poses, origin), origin)
    assert np.allclose(back[:, :2], poses[:, :2])
    assert np.allclose(wrap_angle(back[:, 2] - poses[:, 2]), 0.0)
    # a point 1 m ahead of the origin is (1, 0) locally
    ahead = origin[:2] + np.array([np.cos(0.7), np.sin(0.7)])
    assert np.allclose(to_local(ahead[None], origin), [[1.0, 0.0]])


def test_box_corners_and_overlap():
    c = box_corners(0.0, 0.0, 0.0, 4.0, 2.0)
    assert np.allclose(c, [[2, 1], [2, -1], [-2, -1], [-2, 1]])
    other = box_corners(np.array([3.9, 4.1, 0.0]), np.array([0.0, 0.0, 1.9]), np.array([0.0, 0.0, np.pi / 2]),
                        4.0, 2.0)
    hit = boxes_overlap(c[None], other)
    assert hit.tolist() == [True, False, True]
    # rotated boxes that only overlap by their bounding rectangles are separated
    diag = box_corners(2.9, 2.9, np.pi / 4, 2.0, 2.0)
    assert not boxes_overlap(c, diag)


def test_project_points_on_polyline():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    s_cum = arc_length(line)
    s, lat = project_points(line, s_cum, np.array([[5.0, 1.0], [5.0, -2.0], [11.0, 5.0]]))
    assert np.allclose(s, [5.0, 5.0, 15.0])
    assert np.allclose(lat, [1.0, -2.0, -1.0])


def test_resample_and_offset():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    r = resample_polyline(line, 0.5)
    assert len(r) == 21 and np.allclose(np.diff(r[:, 0]), 0.5)
    left = offset_polyline(r, 1.5)
    assert np.allclose(left[:, 1], 1.5)


def test_smoothstep_ends():
    assert smoothstep5(0.0) == 0.0 and smoothstep5(1.0) == 1.0 and abs(smoothstep5(0.5) - 0.5) < 1e-12
    u = np.linspace(0, 1, 101)
    assert np.all(np.diff(smoothstep5(u)) >= 0)


def test_frozen_scalars_compute_what_python_floats_compute():
    from sah_cli.geometry import frozen_scalars

    c_mul, c_max, c_div = frozen_scalars(1.1, -0.3, 3.7)
    assert c_mul.shape == () and c_mul.dtype == np.float64 and not c_mul.flags.writeable
    a = np.random.default_rng(0).normal(size=15)
    # bit for bit the same float64 operations as with the Python floats
    assert np.array_equal(a * c_mul, a * 1.1) and np.array_equal(np.maximum(a, c_max), np.maximum(a, -0.3))
    assert np.array_equal(a / c_div, a / 3.7) and np.array_equal(np.remainder(a, c_div), np.remainder(a, 3.7))
    with pytest.raises(ValueError):
        c_mul += 1.0
