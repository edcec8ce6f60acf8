"""The paper's metrics on constructed walks with known answers, and on real clips."""
import numpy as np
import pytest

from vinn.config import FeatureConfig
from vinn.training.evaluation import Walks, inter_pose, intra_step, metrics, real_walks

from conftest import FIXTURES


def synthetic(A=4, T=240, J=3, jitter=0.0, spread=0.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(T)
    phase = (t * 2 * np.pi / 60)[None].repeat(A, 0)
    base = np.stack([np.sin(phase), np.cos(phase), np.zeros_like(phase)], -1)[:, :, None].repeat(J, 2)
    offs = rng.normal(0, spread, (A, 1, J, 3))
    local = base + offs + rng.normal(0, jitter, (A, T, J, 3))
    root = np.stack([np.zeros((A, T)), t[None].repeat(A, 0) * 2.0], -1)
    world = local + np.concatenate([root[..., :1], np.zeros((A, T, 1)), root[..., 1:]], -1)[:, :, None]
    c = np.zeros((A, T, 4), bool)
    c[:, (t % 60) < 20, 0:2] = True  # left foot down for the first third of each cycle
    c[:, ((t + 30) % 60) < 20, 2:4] = True
    return Walks(local, world, root, phase, c)


def test_identical_walkers_have_no_inter_variation():
    m = metrics(synthetic(), feet=[0, 1, 2, 2])
    assert m["V_inter"] == pytest.approx(0, abs=1e-9)
    assert m["inter_step"] == pytest.approx(0, abs=1e-9)
    assert m["e_distance"] == pytest.approx(0, abs=1e-9) and m["e_duration"] == pytest.approx(0, abs=1e-9)



def test_the_sums_are_eq_6_to_8():
    m = metrics(synthetic(spread=0.5, jitter=0.2), feet=[0, 1, 2, 2])
    assert m["V_inter"] == pytest.approx(m["inter_pose"] + m["inter_step"]) and m["inter_pose"] > 0
    assert m["V_intra"] == pytest.approx(m["intra_pose"] + m["intra_step"]) and m["intra_pose"] > 0
    assert m["error"] == pytest.approx(m["e_smooth"] + m["e_drift"] + m["e_distance"] + m["e_duration"])
    assert m["e_smooth"] > 0


def test_spread_between_walkers_is_inter_variation():
    a = inter_pose(synthetic(spread=0.0))
    b = inter_pose(synthetic(spread=1.0))
    assert a < 1e-9 < b
    # the median distance from the mean of 3-D normal offsets of std 1 is near 1.5
    assert 1.0 < inter_pose(synthetic(A=200, spread=1.0)) < 2.0


def test_jitter_raises_smoothness_error_and_intra_variation():
    calm, shaky = metrics(synthetic(), [0, 0, 1, 1]), metrics(synthetic(jitter=0.3), [0, 0, 1, 1])
    assert shaky["e_smooth"] > calm["e_smooth"] and shaky["V_intra"] > calm["V_intra"]
    assert intra_step(synthetic()) == pytest.approx(0, abs=1e-9)


def test_real_walks_from_the_capture():
    w = real_walks(FIXTURES, FeatureConfig(), seconds=3.0)
    assert w.local.shape[0] == 2 and w.local.shape[1] == 180  # two straight walks among the fixtures
    m = metrics(w, [FeatureConfig().foot_joints.index(n) for n in FeatureConfig().foot_joints])
    assert m["V_inter"] > 0 and np.isfinite(list(m.values())).all()
