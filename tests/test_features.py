"""Labels checked against what the capture shows, on real clips."""
import math

import numpy as np
import pytest
import torch

from vinn.config import FeatureConfig
from vinn.data.dataset import preprocess
from vinn.data.features import (
    clip_features,
    gait_from_speed,
    global_pose,
    layouts,
    mirror_pose,
    mirror_reflections,
    resample,
)
from vinn.motion.bvh import read_bvh

from conftest import JOG, RUN, TURN, WALK

CFG = FeatureConfig()


def _clip(path, gait="walk", mirror=False):
    m = resample(read_bvh(path), CFG.fps)
    skel, grot, gpos = global_pose(m, CFG.root_joint)
    if mirror:
        pairs = skel.mirror_pairs()
        grot, gpos = mirror_pose(grot, gpos, pairs, mirror_reflections(skel, grot, pairs))
    return skel, clip_features(grot, gpos, skel, gait, "normal", CFG)


def test_resample_doubles_the_frame_rate_and_keeps_poses():
    m = read_bvh(WALK)
    r = resample(m, 60.0)
    assert r.frame_time == pytest.approx(1 / 60)
    assert r.frames == 2 * m.frames - 1
    assert torch.allclose(r.global_positions()[::2], m.global_positions(), atol=1e-6)


def test_phase_advances_once_per_two_steps():
    _, f = _clip(WALK)
    touch = [np.flatnonzero(~c[:-1] & c[1:]) for c in (f.contacts[:, :2].any(1), f.contacts[:, 2:].any(1))]
    steps = sum(len(t) for t in touch)
    cycles = (f.unwrapped_phase[-1] - f.unwrapped_phase[0]) / (2 * math.pi)
    assert steps >= 10
    assert abs(cycles - steps / 2) <= 1.5
    assert (np.diff(f.unwrapped_phase) > 0).all()
    # at each left touch-down the phase is 0 (mod 2 pi), at each right one pi
    for side, t in enumerate(touch):
        ph = np.mod(f.unwrapped_phase[t + 1] - math.pi * side + 0.5, 2 * math.pi) - 0.5
        assert np.abs(ph).max() < 1e-6


@pytest.mark.parametrize("path,gait", [(WALK, "walk"), (RUN, "run")])
def test_contacts_agree_with_foot_height_and_speed(path, gait):
    skel, f = _clip(path, gait)
    idx = [skel.index(n) for n in CFG.foot_joints]
    h = f.gpos[:, idx, 1]
    v = np.linalg.norm(np.gradient(f.gpos[:, idx], axis=0), axis=-1) * CFG.fps
    c = f.contacts
    assert c.any(0).all() and (~c).any(0).all()
    # in contact: low and slow; high in the air: never in contact
    assert np.median(v[c]) < 20 and np.median(v[~c]) > 100
    assert (h[c] - h.min(0)[None].repeat(len(h), 0)[c]).max() < CFG.contact_height + 1e-6
    assert not c[h > h.min(0) + 15].any()
    # left and right feet alternate: rarely both in the air while walking
    left, right = c[:, :2].any(1), c[:, 2:].any(1)
    if gait == "walk":
        assert (left | right).mean() > 0.9


def test_walk_gets_the_walk_gait_and_run_the_run_gait():
    _, w = _clip(WALK, "walk")
    _, r = _clip(RUN, "run")
    g = CFG.gaits
    assert w.gait[len(w.gait) // 2, g.index("walk")] > 0.99
    assert r.gait[len(r.gait) // 2, g.index("run")] > 0.99
    assert np.allclose(w.gait.sum(1), 1, atol=1e-6)


def test_a_runs_gait_follows_its_speed_so_a_jog_is_part_walk():
    """One label for every run let the network run at its runs' mean speed whatever the
    path asked: a slow run (dataset-1's sad style, 1.6 m/s) goes in as half walk."""
    _, jog = _clip(JOG, "run")
    _, run = _clip(RUN, "run")
    walk, run_col = CFG.gaits.index("walk"), CFG.gaits.index("run")
    mid = slice(len(jog.gait) // 4, 3 * len(jog.gait) // 4)
    assert 0.45 < jog.gait[mid, run_col].mean() < 0.6 and jog.gait[mid, walk].mean() > 0.4
    assert run.gait[len(run.gait) // 4:3 * len(run.gait) // 4, run_col].mean() > 0.95
    assert np.allclose(jog.gait.sum(1), 1, atol=1e-6)
    share = gait_from_speed(np.linspace(0.6, 4.0, 50), CFG, "run")[:, run_col]
    assert (np.diff(share) >= 0).all() and share[0] == CFG.jog_run_share and share[-1] == 1
    from vinn.config import feature_config_from_dict, to_dict
    old = {k: v for k, v in to_dict(CFG).items() if k != "jog_run_share"}
    assert feature_config_from_dict(old).jog_run_share == 1  # weights trained before: one label per run


@pytest.mark.parametrize("path", [WALK, TURN])
def test_root_frame_faces_the_direction_of_travel(path):
    _, f = _clip(path)
    vel = np.gradient(f.root_pos, axis=0)[:, [0, 2]]
    speed = np.linalg.norm(vel, axis=1)
    fwd = np.stack([np.sin(f.heading), np.cos(f.heading)], 1)
    moving = speed * CFG.fps > 50
    cos = (fwd * vel).sum(1)[moving] / speed[moving]
    assert np.median(cos) > 0.97 and cos.min() > 0.5


def test_mirroring_swaps_sides_and_flips_turns():
    skel, f = _clip(TURN)
    _, m = _clip(TURN, mirror=True)
    # a left turn becomes a right turn
    turn = np.unwrap(f.heading)[-1] - np.unwrap(f.heading)[0]
    mturn = np.unwrap(m.heading)[-1] - np.unwrap(m.heading)[0]
    assert abs(turn) > 0.5 and mturn == pytest.approx(-turn, abs=1e-6)
    # left foot contacts become right foot contacts
    assert (m.contacts[:, :2] == f.contacts[:, 2:]).mean() > 0.97
    # mirrored rotations still drive the skeleton to the mirrored positions
    from vinn.motion.rotations import quat_rotate
    mo = resample(read_bvh(TURN), CFG.fps)
    s, grot, gpos = global_pose(mo, CFG.root_joint)
    pairs = s.mirror_pairs()
    mr, mp = mirror_pose(grot, gpos, pairs, mirror_reflections(s, grot, pairs))
    for j in range(1, len(s)):
        p = s.parents[j]
        bone = quat_rotate(mr[:, p], s.offsets_tensor()[j].expand(len(mr), 3))
        assert (mp[:, p] + bone - mp[:, j]).abs().max() < 0.2  # the rig is symmetric to 0.1 cm


def test_mirrored_rotations_pose_the_mirrored_body_for_every_joint(fixture_dir):
    """The mirror of the training data, through FK of its rotations, lands every joint on
    the mirrored positions, on every real fixture clip (the rig is symmetric to 0.4 mm)."""
    from vinn.data.dataset import bvh_files, rig_reflections
    from vinn.data.features import local_from_global
    from vinn.motion.skeleton import forward_kinematics
    files = bvh_files(fixture_dir)
    S = rig_reflections(files, CFG)
    for f in files:
        s, grot, gpos = global_pose(resample(read_bvh(f), CFG.fps), CFG.root_joint)
        mr, mp = mirror_pose(grot, gpos, s.mirror_pairs(), S)
        lp = s.offsets_tensor().expand(len(mr), -1, -1).clone()
        lp[:, 0] = mp[:, 0]
        _, fk = forward_kinematics(s.parents, local_from_global(s.parents, mr), lp)
        err = (fk - mp).norm(dim=-1)
        assert err.max() < 0.06, (f.name, s.names[int(err.max(0).values.argmax())], float(err.max()))


def test_mirror_reflections_follow_the_bone_offsets():
    """On a rig whose right side points along -x, S must carry each child's offset onto its
    counterpart's (the sign that closeness alone got wrong for forearms and feet)."""
    from vinn.data.features import mirror_reflections
    from vinn.motion.skeleton import Skeleton
    skel = Skeleton(("Hips", "Leg_L", "Foot_L", "Leg_R", "Foot_R"), (-1, 0, 1, 0, 3),
                    ((0, 0, 0), (0, -10, 5), (40, 0, 0), (0, -10, -5), (-40, 0, 0)))
    grot = torch.tensor([[1.0, 0, 0, 0]]).expand(3, 5, 4).double()
    S = mirror_reflections(skel, grot, skel.mirror_pairs())
    off = skel.offsets_tensor()
    for j, p in enumerate(skel.mirror_pairs()):
        for c in skel.children(j):
            assert torch.allclose(S[j] @ off[c], off[skel.mirror_pairs()[c]])
        assert torch.det(S[j]) < 0


def test_gesture_labels_follow_the_raised_hand_and_swap_when_mirrored():
    from vinn.data.features import gesture_labels, mirrored_gestures

    from conftest import RAISE
    m = resample(read_bvh(RAISE), CFG.fps)
    skel, grot, gpos = global_pose(m, CFG.root_joint)
    lab = gesture_labels(gpos, skel, ("raise-left",), CFG)
    k = CFG.gestures.index("raise-left")
    hand = gpos[:, skel.index("Hand_L"), 1].numpy()
    on = lab[:, k] > 0.5
    assert 0.2 < on.mean() < 0.95 and lab[:, [c for c in range(len(CFG.gestures)) if c != k]].max() == 0
    assert hand[on].mean() > hand[~on].mean() + 15  # on while the hand is up
    assert lab[-1, k] < 0.05  # off again once it comes down
    assert mirrored_gestures(("raise-left", "wave-right")) == ("raise-right", "wave-left")
    pairs = skel.mirror_pairs()
    _, mpos = mirror_pose(grot, gpos, pairs, mirror_reflections(skel, grot, pairs))
    mlab = gesture_labels(mpos, skel, mirrored_gestures(("raise-left",)), CFG)
    assert np.allclose(mlab[:, CFG.gestures.index("raise-right")], lab[:, k], atol=1e-6)


def test_x_and_y_follow_the_layout(small_data):
    xl, yl = layouts(CFG, 21)
    assert small_data.x.shape[1] == xl.size and small_data.y.shape[1] == yl.size
    assert np.isfinite(small_data.x).all() and np.isfinite(small_data.y).all()
    s = small_data.meta["summary"]
    assert s["clips"] == 6 and s["frame_pairs"] == len(small_data.x)
    # mirrored copies double the data
    assert s["frame_pairs"] == 2 * (s["source_frames_60fps"] - s["clips"])
    std = np.asarray(small_data.meta["stats"]["y_std"])
    jp = yl.slice("joint_pos")
    assert np.allclose(std[jp], std[jp][0])  # PFNN's per-group standard deviation


def test_preprocess_is_deterministic(fixture_dir, small_data):
    again = preprocess(fixture_dir, workers=2, progress=False)
    assert np.array_equal(again.x, small_data.x) and np.array_equal(again.y, small_data.y)
    assert again.meta["summary"] == small_data.meta["summary"]


def test_style_comes_from_a_configurable_file_name_pattern(tmp_path):
    from vinn.data.features import parse_name
    assert parse_name("dataset-2_walk_elderly_002", CFG) == ("walk", "elderly")
    cfg = FeatureConfig(name_pattern=r"^(?P<style>[a-z]+)-(?P<content>[a-z]+)$")
    assert parse_name("youthful-run", cfg) == ("run", "youthful")
    assert parse_name("no pattern here", CFG) == (None, CFG.styles[0])
