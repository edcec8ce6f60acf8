import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from vinn.motion import rotations as R
from vinn.motion.skeleton import forward_kinematics

ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]


@pytest.mark.parametrize("order", ORDERS)
def test_euler_matches_scipy_and_inverts(order):
    ang = torch.rand(50, 3, dtype=torch.float64) * 2 - 1
    m = R.euler_to_matrix(ang, order)
    ref = Rotation.from_euler(order, ang.numpy()).as_matrix()  # uppercase = intrinsic
    assert np.allclose(m.numpy(), ref, atol=1e-12)
    assert torch.allclose(R.matrix_to_euler(m, order), ang, atol=1e-10)


def test_quaternion_matrix_sixd_round_trips():
    q = R.normalize(torch.randn(200, 4, dtype=torch.float64))
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
    m = R.quat_to_matrix(q)
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix()
    assert np.allclose(m.numpy(), ref, atol=1e-12)
    assert torch.allclose(R.matrix_to_quat(m), q, atol=1e-10)
    assert torch.allclose(R.sixd_to_matrix(R.matrix_to_sixd(m)), m, atol=1e-10)
    v = torch.randn(200, 3, dtype=torch.float64)
    assert torch.allclose(R.quat_rotate(q, v), (m @ v[..., None])[..., 0], atol=1e-10)
    assert torch.allclose(
        R.quat_mul(q, R.quat_inv(q)), torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(200, 4), atol=1e-12
    )


def test_slerp_endpoints_and_midpoint():
    a = R.yaw_quat(torch.tensor([0.0], dtype=torch.float64))
    b = R.yaw_quat(torch.tensor([1.0], dtype=torch.float64))
    assert torch.allclose(R.quat_slerp(a, b, torch.tensor([0.0], dtype=torch.float64)), a)
    assert torch.allclose(R.quat_slerp(a, b, torch.tensor([1.0], dtype=torch.float64)), b)
    mid = R.quat_slerp(a, b, torch.tensor([0.5], dtype=torch.float64))
    assert torch.allclose(mid, R.yaw_quat(torch.tensor([0.5], dtype=torch.float64)), atol=1e-12)


def test_forward_kinematics_chain_batched():
    parents = (-1, 0, 1)
    rot = R.yaw_quat(torch.full((4, 3), math.pi / 2, dtype=torch.float64))
    pos = torch.tensor([[0.0, 0, 0], [0, 0, 1], [0, 0, 1]], dtype=torch.float64).expand(4, 3, 3)
    _, g = forward_kinematics(parents, rot, pos)
    # each joint turns a further 90 degrees about +Y: +Z becomes +X, then -Z
    assert torch.allclose(g[:, 1], torch.tensor([1.0, 0, 0], dtype=torch.float64).expand(4, 3), atol=1e-12)
    assert torch.allclose(g[:, 2], torch.tensor([1.0, 0, -1], dtype=torch.float64).expand(4, 3), atol=1e-12)
