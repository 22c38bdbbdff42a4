import numpy as np
import pytest

from aoc_core.sim import geometry as g


@pytest.mark.parametrize("n", [1, 7, 100, 1000])
def test_fibonacci_size_and_unit_norm(n):
    d = g.fibonacci_directions(n)
    assert d.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)


def test_fibonacci_is_near_uniform():
    d = g.fibonacci_directions(500)
    cos = d @ d.T
    np.fill_diagonal(cos, -1.0)
    nn = np.degrees(np.arccos(cos.max(1)))  # angle to the nearest neighbour
    assert nn.std() / nn.mean() < 0.1
    assert nn.min() / nn.max() > 0.6
    # every hemisphere holds half of the points, whichever way it faces
    for axis in np.random.default_rng(0).normal(size=(20, 3)):
        share = (d @ axis > 0).mean()
        assert abs(share - 0.5) < 0.03
    with pytest.raises(ValueError):
        g.fibonacci_directions(0)


def test_look_at_conventions():
    for d in g.fibonacci_directions(50):
        R = g.look_at_rotation(d)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)
        np.testing.assert_allclose(R @ d, [0, 0, -1], atol=1e-12)  # the object centre is straight ahead
        np.testing.assert_allclose(g.camera_position(R, 2.0), 2.0 * d, atol=1e-12)
    R = g.look_at_rotation(np.array([0.0, -1.0, 0.0]))  # camera in front, level
    np.testing.assert_allclose(R @ [1, 0, 0], [1, 0, 0], atol=1e-12)  # object +X is image right
    np.testing.assert_allclose(R @ [0, 0, 1], [0, -1, 0], atol=1e-12)  # object up is image up (-y)
    top = g.look_at_rotation(np.array([0.0, 0.0, 1.0]))  # degenerate with "up": still a rotation
    np.testing.assert_allclose(top @ top.T, np.eye(3), atol=1e-12)


def test_view_grid_and_angles():
    R, di, ki = g.view_grid(10, 4)
    assert R.shape == (40, 3, 3)
    assert list(di[:5]) == [0, 0, 0, 0, 1] and list(ki[:5]) == [0, 1, 2, 3, 0]
    np.testing.assert_allclose(g.rotation_angle_deg(R[0], R[1]), 90.0, atol=1e-9)
    np.testing.assert_allclose(R[1], g.inplane_rotation(np.pi / 2) @ R[0], atol=1e-12)
    # in-plane steps keep the optical axis
    np.testing.assert_allclose(R[1][2], R[0][2], atol=1e-12)
