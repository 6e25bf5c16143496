"""Hand-computed checks of the dynamics-feature extractor (paper eqs. 4, 6-8) and the kinematic feature layout."""

from __future__ import annotations

import numpy as np
import pytest

from common.prior.features import (
    FEATURE_GROUPS,
    KIN_DIM,
    XI_DIM,
    XI_LAYOUT,
    Z_DIM,
    Z_LAYOUT,
    FeatureStats,
    WindowBuffer,
    conditioned_features,
    dynamics_features,
    feature_mask,
    heading_rotate,
    kinematic_features,
    newton_residual,
    normalize,
    windows_from_sequence,
)


def test_layout_dims_and_order() -> None:
    assert Z_DIM == 16 and XI_DIM == 22
    assert [(k, s.start, s.stop) for k, s in Z_LAYOUT.items()] == [
        ("v_com_h", 0, 3),
        ("L_com_h", 3, 6),
        ("Ldot_xy_h", 6, 8),
        ("f_L_h", 8, 11),
        ("f_R_h", 11, 14),
        ("c_L", 14, 15),
        ("c_R", 15, 16),
    ]
    assert XI_LAYOUT["v_cmd"] == slice(16, 19) and XI_LAYOUT["e"] == slice(19, 22)
    assert set(FEATURE_GROUPS) >= {
        "momentum",
        "contact_force",
        "contact_indicator",
        "com_velocity",
        "command",
        "tracking_error",
    }


def test_heading_rotate_hand_computed() -> None:
    # yaw = 90 deg: world x-axis seen from a frame turned +90 deg is -y_h; world y is +x_h; z unchanged.
    out = heading_rotate(np.array([[1.0, 0.0, 2.0], [0.0, 1.0, -1.0]]), np.array([np.pi / 2, np.pi / 2]))
    np.testing.assert_allclose(out, [[0.0, -1.0, 2.0], [1.0, 0.0, -1.0]], atol=1e-12)
    # yaw = 30 deg, v = (2, 0, 0): (2 cos30, -2 sin30, 0) = (1.7320508, -1, 0)
    np.testing.assert_allclose(heading_rotate(np.array([2.0, 0, 0]), np.pi / 6), [np.sqrt(3), -1.0, 0.0])


def test_dynamics_features_hand_computed() -> None:
    m, g = 10.0, 10.0  # weight 100 N
    z = dynamics_features(
        v_com_w=np.array([0.0, 1.0, 0.1]),
        L_com_w=np.array([1.0, 0.0, 3.0]),
        Ldot_com_w=np.array([0.0, 2.0, 9.0]),
        f_L_w=np.array([0.0, 10.0, 100.0]),
        f_R_w=np.array([0.0, 0.0, 0.0]),
        contact=np.array([1.0, 0.0]),
        yaw=np.pi / 2,
        mass=m,
        gravity=g,
    )
    # rotate by -90 deg: (x, y, z) -> (y, -x, z)
    expected = [1.0, 0.0, 0.1, 0.0, -1.0, 3.0, 2.0, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    np.testing.assert_allclose(z, expected, atol=1e-12)


def test_conditioned_features_hand_computed() -> None:
    z = np.zeros(16)
    z[0:3] = [0.8, -0.1, 0.0]
    xi = conditioned_features(z, np.array([1.0, 0.0, 0.5]), 0.2)
    # e = [0.8 - 1.0, -0.1 - 0.0, 0.2 - 0.5] = [-0.2, -0.1, -0.3]
    np.testing.assert_allclose(xi[16:19], [1.0, 0.0, 0.5])
    np.testing.assert_allclose(xi[19:22], [-0.2, -0.1, -0.3], atol=1e-12)
    # batched [E] leading dim
    assert conditioned_features(np.zeros((5, 16)), np.zeros((5, 3)), np.zeros(5)).shape == (5, 22)


def test_newton_residual_hand_computed_with_per_frame_yaw() -> None:
    # dt = 0.1 s, g = 10 m/s^2. Three frames; each is rotated back to the world with its own yaw.
    z = np.zeros((3, 16))
    yaw = np.array([0.0, np.pi / 2, np.pi / 2])
    z[0, 0:3] = [1.0, 0.0, 0.0]  # yaw 0: world v = (1, 0, 0)
    z[1, 0:3] = [0.0, -1.0, 0.0]  # yaw 90 deg: heading (0, -1, 0) is world (1, 0, 0): no acceleration
    z[1, 10] = z[1, 13] = 0.5  # f_L, f_R z = m g / 2 each: carried weight, residual 0
    z[2, 0:3] = [1.2, 0.0, 0.0]  # yaw 90 deg: world v = (0, 1.2, 0)
    z[2, 8:11] = [0.1, 0.0, 0.5]  # f_L heading (0.1, 0, 0.5) m g is world (0, 0.1, 0.5) m g
    z[2, 13] = 0.5
    # frame 1: (v_1 - v_0) / (dt g) = 0, residual 0 - (0, 0, 1) + (0, 0, 1) = 0
    # frame 2: (v_2 - v_1) / (dt g) = ((0, 1.2, 0) - (1, 0, 0)) / 1 = (-1, 1.2, 0); minus (0, 0.1, 1), plus (0, 0, 1)
    np.testing.assert_allclose(newton_residual(z, yaw, 0.1, 10.0), [[0.0, 0.0, 0.0], [-1.0, 1.1, 0.0]], atol=1e-12)


def test_windows_from_sequence_hand_computed() -> None:
    xi = np.arange(10.0).reshape(5, 2)  # frames [0,1], [2,3], [4,5], [6,7], [8,9]
    w = windows_from_sequence(xi, 3)
    np.testing.assert_array_equal(w, [[0, 1, 2, 3, 4, 5], [2, 3, 4, 5, 6, 7], [4, 5, 6, 7, 8, 9]])
    with pytest.raises(ValueError):
        windows_from_sequence(xi, 6)


def test_window_buffer_matches_sequence_windows_and_fill_policy() -> None:
    buf = WindowBuffer(num_envs=2, K=3, F=2)
    buf.reset([0, 1], np.array([[0.0, 1.0], [10.0, 11.0]]))
    w = buf.push(np.array([[2.0, 3.0], [12.0, 13.0]]))
    # first frame repeated: [f0, f0, f1]
    np.testing.assert_array_equal(w, [[0, 1, 0, 1, 2, 3], [10, 11, 10, 11, 12, 13]])
    w = buf.push(np.array([[4.0, 5.0], [14.0, 15.0]]))
    np.testing.assert_array_equal(w[0], windows_from_sequence(np.arange(6.0).reshape(3, 2), 3)[0])
    # reset env 1 only, lazily: next push fills its window with the pushed frame
    buf.reset([1])
    w = buf.push(np.array([[6.0, 7.0], [20.0, 21.0]]))
    np.testing.assert_array_equal(w, [[2, 3, 4, 5, 6, 7], [20, 21, 20, 21, 20, 21]])


def test_feature_mask_drops_groups_in_every_frame() -> None:
    mask = feature_mask(XI_LAYOUT, ["momentum"], K=2)
    assert mask.shape == (44,)
    # momentum = L (3) + Ldot_xy (2) = 5 dims per frame -> 17 kept per frame
    assert mask.sum() == 2 * 17
    assert not mask[3:8].any() and not mask[22 + 3 : 22 + 8].any() and mask[:3].all()
    assert feature_mask(XI_LAYOUT, ["contact_force", "contact_indicator"], K=1).sum() == 22 - 8
    with pytest.raises(ValueError, match="unknown feature group 'nope'"):
        feature_mask(XI_LAYOUT, ["nope"], K=1)


def test_feature_stats_floor_and_normalize() -> None:
    w = np.array([[0.0, 1.0, 5.0], [2.0, 1.0, 5.0]])
    st = FeatureStats.from_windows(w, std_floor=1e-2)
    # mean (1, 1, 5); std (1, 0 -> 0.01, 0 -> 0.01)
    np.testing.assert_allclose(st.mean, [1.0, 1.0, 5.0])
    np.testing.assert_allclose(st.std, [1.0, 0.01, 0.01])
    np.testing.assert_allclose(normalize(w, st), [[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    st2 = FeatureStats.from_dict(st.to_dict())
    np.testing.assert_array_equal(st2.std, st.std)
    np.testing.assert_array_equal(st.select(np.array([True, False, True])).mean, [1.0, 5.0])


def test_kinematic_features_layout() -> None:
    out = kinematic_features(
        qpos_j=np.ones((4, 29)),
        qvel_j=2 * np.ones((4, 29)),
        ee_pos_b=3 * np.ones((4, 4, 3)),
        base_linvel_b=4 * np.ones((4, 3)),
        base_angvel_b=5 * np.ones((4, 3)),
    )
    assert out.shape == (4, KIN_DIM) and KIN_DIM == 76
    np.testing.assert_array_equal(out[0, [0, 29, 58, 70, 73]], [1, 2, 3, 4, 5])
