"""The batched controller, clips and pictures, on a tiny model trained on real clips."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from vinn.config import ControllerConfig
from vinn.nets.checkpoint import load_checkpoint
from vinn.runtime.controller import CODE_STREAM, Controller, sixd_to_quat
from vinn.runtime.rng import normals
from vinn.runtime.synthesis import ClipSpec, clip_motion, generate, validate

from conftest import same_motion


@pytest.fixture(scope="module")
def tiny(tiny_model_dir):
    return load_checkpoint(tiny_model_dir)


@pytest.fixture(scope="module")
def shipped():
    """The shipped default model: locomotion quality needs a trained network."""
    from vinn.nets.checkpoint import shipped_models
    if "vinn-var1n2n3" not in shipped_models():
        pytest.skip("the default model is not shipped in this checkout")
    return load_checkpoint("vinn-var1n2n3")


@pytest.fixture(scope="module")
def tiny_pfnn(tmp_path_factory, small_data):
    from vinn.training.train import train

    from conftest import tiny_config
    out = tmp_path_factory.mktemp("pfnn")
    train(tiny_config("tiny-pfnn", kind="pfnn", variational=()), small_data, out, progress=False, log=lambda *_: None)
    return load_checkpoint(out)


def walk(model, seeds, ticks=120, **cfg):
    ctl = Controller(model, ControllerConfig(**cfg))
    ids = ctl.add(seeds=seeds)
    ctl.set_controls(ids, velocity=[0.0, 1.3])
    return np.stack([ctl.tick().positions for _ in range(ticks)], 1), ctl


def test_tick_quaternions_match_the_rotation_module():
    import torch

    from vinn.motion import rotations as R
    g = torch.Generator().manual_seed(0)
    q = R.normalize(torch.randn(400, 4, generator=g, dtype=torch.float64))
    q[:100, 0] = 1e-3  # rotations close to 180 degrees, where 1 + trace vanishes
    q = R.normalize(q)
    sixd = R.matrix_to_sixd(R.quat_to_matrix(q)).reshape(20, 20, 6)
    heading = torch.rand(20, dtype=torch.float64) * 6
    ref = R.matrix_to_quat(R.sixd_to_matrix(sixd))
    ref[:, 0] = R.quat_mul(R.yaw_quat(heading), ref[:, 0])
    ref = ref * torch.where(ref[..., :1] < 0, -1.0, 1.0)
    got = sixd_to_quat(sixd.float().numpy(), heading.float().numpy())
    got = got * np.where(got[..., :1] < 0, -1.0, 1.0)
    assert np.abs(got - ref.numpy()).max() < 1e-5


def test_counter_based_streams_are_per_avatar():
    a = normals(np.array([1, 2, 3]), np.array([0, 5, 9]), 16)
    b = normals(np.array([2]), np.array([5]), 16)
    assert np.array_equal(a[1], b[0])
    z = normals(np.arange(4000), np.zeros(4000, np.int64), 64)
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1) < 0.01


def test_same_seed_same_frames_bit_for_bit_whatever_the_batch(tiny):
    alone, _ = walk(tiny, [7])
    crowd, _ = walk(tiny, [1, 7, 9, 11])
    assert same_motion(alone[0], crowd[1])
    assert not np.allclose(crowd[0], crowd[1])  # other seeds walk otherwise


def test_shipped_model_keeps_an_avatars_bits_in_a_crowd(shipped):
    """At the shipped sizes a plain bf16 product changed the bits in a crowd of 37. A crowd
    of 300 runs on both cores (its upper rows, seed 7's among them, on vinn/runtime/rows.py's
    second thread)."""
    alone, _ = walk(shipped, [7], ticks=30)
    for others in (36, 299):
        crowd, _ = walk(shipped, list(range(1000, 1000 + others)) + [7], ticks=30)
        assert same_motion(alone[0], crowd[others]), others


def test_two_controllers_ticking_at_once_on_two_threads_keep_their_bits(shipped):
    """A server ticks its real-time and lockstep controllers on two threads at once: a
    crowd big enough to be cut in halves (vinn/runtime/rows.py) and a lone avatar walk exactly as
    each does alone."""
    from concurrent.futures import ThreadPoolExecutor
    crowd, one = list(range(300)), [7]
    alone = [walk(shipped, crowd, ticks=20)[0], walk(shipped, one, ticks=20)[0]]
    with ThreadPoolExecutor(2) as pool:
        futures = [pool.submit(walk, shipped, crowd, 20), pool.submit(walk, shipped, one, 20)]
        together = [f.result()[0] for f in futures]
    assert all(np.array_equal(a, b) for a, b in zip(alone, together))


def test_pfnn_seeds_differ_only_by_the_take_code(tiny_pfnn):
    p, ctl = walk(tiny_pfnn, [1, 2, 3], ticks=60)
    assert not np.array_equal(p[0], p[1])  # each seed its own take code
    codes = ctl.state["code"]
    assert codes.shape == (3, tiny_pfnn.features.take_code) and len(np.unique(codes[:, 0])) == 3
    # with one code for all, the PFNN's frames are the same: it draws no eps
    ctl = Controller(tiny_pfnn)
    ids = ctl.add(seeds=[1, 2, 3])
    ctl.state["code"][:] = codes[0]
    ctl.set_controls(ids, velocity=[0.0, 1.3])
    q = np.stack([ctl.tick().positions for _ in range(60)], 1)
    assert np.array_equal(q[0], q[1]) and np.array_equal(q[1], q[2]) and np.array_equal(q[0], p[0])


def test_a_take_code_is_drawn_from_its_own_styles_people(tiny):
    """Training writes each style's codes' spread; an avatar's code comes from its style's,
    the same seed at the same place in each, and a style change redraws it there."""
    spreads = tiny.meta["take_code"]["styles"]
    assert {"normal", "elderly"} <= set(spreads)
    n = normals(np.array([5], np.uint64) ^ np.uint64(CODE_STREAM), np.zeros(1, np.int64), tiny.features.take_code)[0]
    ctl = Controller(tiny)
    ids = ctl.add(seeds=[5, 5], styles=["normal", "elderly"])
    for row, style in enumerate(("normal", "elderly")):
        sp = spreads[style]
        want = np.asarray(sp["mean"], np.float32) + np.asarray(sp["chol"], np.float32) @ n
        assert np.allclose(ctl.state["code"][row], want, atol=1e-5)
    assert not np.allclose(ctl.state["code"][0], ctl.state["code"][1])
    ctl.set_controls(ids[:1], style="elderly")
    assert np.array_equal(ctl.state["code"][0], ctl.state["code"][1])


def test_avatars_come_and_go_between_ticks(tiny):
    ctl = Controller(tiny)
    a = ctl.add(seeds=[1, 2])
    ctl.tick()
    ctl.add(seeds=[3])
    fr = ctl.tick()
    assert list(fr.ids) == [0, 1, 2] and list(fr.frame) == [2, 2, 1]
    ctl.remove(a[:1])
    fr = ctl.tick()
    assert list(fr.ids) == [1, 2] and len(ctl) == 2
    with pytest.raises(KeyError):
        ctl.set_controls([0], speed=1.0)


def test_bad_controls_change_nothing(tiny):
    ctl = Controller(tiny)
    ids = ctl.add(seeds=[1])
    before = {k: v.copy() for k, v in ctl.state.items()}
    for bad in ({"velocity": [math.nan, 0]}, {"speed": 100.0}, {"gait": "fly"}, {"style": "robot"},
                {"speed": 1.0, "style": "robot"}, {"trajectory": [[0, 0]]}):
        with pytest.raises(ValueError):
            ctl.set_controls(ids, **bad)
    assert all(np.array_equal(before[k], ctl.state[k]) for k in before)


def test_seeds_take_the_whole_uint64_range_and_nothing_else(tiny):
    ctl = Controller(tiny)
    ids = ctl.add(seeds=[0, 2**63, 2**64 - 1])
    assert ctl.state["seed"].tolist() == [0, 2**63, 2**64 - 1]
    assert np.isfinite(ctl.tick(ids).positions).all()
    for bad in ([-1], [2**64], [0.5]):
        with pytest.raises(ValueError, match="seeds"):
            ctl.add(seeds=bad)
    assert len(ctl) == 3


def test_a_far_trajectory_steers_but_does_not_fling(tiny):
    """Desired points are pulled to what max_speed reaches by their time: a path 9 km off
    moves the avatar no faster than max_speed; one past max_position (or past what float32
    centimetres hold) is refused and changes nothing."""
    ctl = Controller(tiny)
    ids = ctl.add(seeds=[1, 2])
    for ticks in range(1, 61):
        ctl.set_controls(ids, trajectory=[[9e3, -9e3]] * 5)
        fr = ctl.tick(ids)
    moved = np.linalg.norm(fr.root_position[:, [0, 2]], axis=1)  # from the origin, where they started
    assert np.isfinite(fr.positions).all() and (moved <= ctl.max_speed * ticks / tiny.features.fps).all()
    before = ctl.snapshot(ids)
    for far in ([[1e6, 1e6]] * 5, [[3.4e38, -3.4e38]] * 5):
        with pytest.raises(ValueError, match="trajectory"):
            ctl.set_controls(ids, trajectory=far)
    assert all(np.array_equal(before[k], v) for k, v in ctl.snapshot(ids).items())


def test_start_positions_past_float32_precision_are_refused(tiny):
    """Positions are float32 centimetres: a start beyond max_position (or not finite) is
    refused, before anything changes."""
    ctl = Controller(tiny)
    for bad in ([[2e4, 0]], [[0, -3.3e38]], [[math.nan, 0]]):
        with pytest.raises(ValueError, match="from the origin|finite"):
            ctl.add(seeds=[1], positions=bad)
    with pytest.raises(ValueError, match="heading"):
        ctl.add(seeds=[1], headings=[math.inf])
    assert len(ctl) == 0
    ids = ctl.add(seeds=[1], positions=[[ctl.cfg.max_position, -ctl.cfg.max_position]])
    assert np.isfinite(ctl.tick(ids).positions).all()


def test_sampling_modes_and_the_smooth_jump(tiny):
    """step holds eps between contacts; frame changes it every frame; smooth never jumps."""
    jumps = {}
    for mode in ("frame", "step", "smooth"):
        ctl = Controller(tiny, ControllerConfig(sampling=mode))
        ctl.set_controls(ctl.add(seeds=np.arange(20)), velocity=[0.0, 1.3])
        eps = []
        for _ in range(180):
            eps.append(ctl.current_eps().copy())
            ctl.tick()
        d = np.linalg.norm(np.diff(np.stack(eps), axis=0), axis=-1)  # (T-1, N)
        jumps[mode] = d.max()
        if mode == "step":
            assert (d == 0).mean() > 0.8 and d.max() > 10  # held, then a fresh sample
    assert jumps["smooth"] < 0.25 * jumps["step"]
    assert jumps["frame"] > 10


def test_controls_steer(shipped):
    ctl = Controller(shipped)
    ids = ctl.add(seeds=[1, 2], headings=[0.0, 0.0])
    ctl.set_controls(ids[:1], velocity=[1.0, 0.0])  # walk towards +x
    ctl.set_controls(ids[1:], gait="stand")
    for _ in range(240):
        fr = ctl.tick()
    assert fr.root_position[0, 0] > 0.3
    assert abs(math.atan2(math.sin(fr.heading[0] - math.pi / 2), math.cos(fr.heading[0] - math.pi / 2))) < 0.8
    assert np.linalg.norm(fr.root_position[1]) < np.linalg.norm(fr.root_position[0])


def test_clip_specs_are_checked_before_work(tiny):
    for spec, words in ((ClipSpec(frames=0), "frames"), (ClipSpec(gait="fly"), "gait"),
                        (ClipSpec(speed=-1), "speed"), (ClipSpec(path=[(0, 1)], turn=5), "path or a turn"),
                        (ClipSpec(gait="stand", speed=1.0), "contradicts"), (ClipSpec(sampling="x"), "sampling"),
                        (ClipSpec(style="robot"), "style"), (ClipSpec(turn=math.inf), "finite")):
        with pytest.raises(ValueError, match=words):
            validate(spec, tiny)


def test_batch_of_clips_equals_clips_alone(tiny):
    specs = [ClipSpec(frames=60, seed=s) for s in (1, 2, 3)]
    together = generate(tiny, specs)
    alone = generate(tiny, specs[1:2])
    assert same_motion(together[1].stacked("positions"), alone[0].stacked("positions"))


def test_path_is_followed_and_the_avatar_stops(shipped):
    clip = generate(shipped, [ClipSpec(frames=900, path=[(0.0, 2.0), (1.5, 3.5)], seed=1)])[0]
    root = clip.stacked("root_position")[:, [0, 2]]
    d = np.linalg.norm(root - np.array([1.5, 3.5]), axis=1)
    assert d.min() < 1.0
    assert np.linalg.norm(root[-1] - root[-30]) < 0.3  # standing at the end


def test_foot_ik_holds_feet_in_contact(shipped):
    locked, free = generate(shipped, [ClipSpec(frames=240, gait="walk", seed=3),
                                      ClipSpec(frames=240, gait="walk", seed=3, foot_ik=False)])
    j = shipped.skeleton.index("Foot_L")
    c = locked.stacked("contacts")[:, 0] > 0.5  # the left heel
    both = c[1:] & c[:-1]
    assert both.sum() > 20
    slide = lambda clip: np.linalg.norm(np.diff(clip_motion(shipped, clip).global_positions().numpy()[:, j, [0, 2]],
                                                axis=0), axis=1)[both].mean()
    assert slide(locked) < 0.5 * slide(free) + 1e-6
    # the frames' positions are the FK of their (corrected) rotations
    pos = clip_motion(shipped, locked).global_positions().numpy() / 100
    assert np.abs(pos - locked.stacked("positions")).max() < 1e-3


@pytest.mark.slow
def test_cli_clip_and_render(tmp_path, tiny_model_dir):
    out = tmp_path / "walk.bvh"
    r = subprocess.run([sys.executable, "-m", "vinn", "clip", "--model", str(tiny_model_dir), "--seconds", "1",
                        "--gait", "walk", "--seed", "3", "-o", str(out)], capture_output=True, text=True, check=True)
    assert "60 frames" in r.stdout
    from vinn.motion.bvh import read_bvh
    assert read_bvh(out).frames == 60
    bad = subprocess.run([sys.executable, "-m", "vinn", "clip", "--model", str(tiny_model_dir),
                          "--seconds", "1", "--frames", "5", "-o", str(out)], capture_output=True, text=True)
    assert bad.returncode == 2 and "not both" in bad.stderr
    for name in ("still.png", "anim.gif"):
        subprocess.run([sys.executable, "-m", "vinn", "render", str(out), "-o", str(tmp_path / name),
                        "--view", "side", "--step", "6"], check=True, capture_output=True)
        data = (tmp_path / name).read_bytes()
        assert data[:4] in (b"\x89PNG", b"GIF8")


def test_a_ten_second_walk_travels_at_walking_speed(shipped, tmp_path):
    bvhio = pytest.importorskip("bvhio")
    from vinn.motion.bvh import write_bvh
    clip = generate(shipped, [ClipSpec(frames=600, gait="walk", seed=7)])[0]
    root = clip.stacked("root_position")
    speed = np.linalg.norm(root[-1, [0, 2]] - root[60, [0, 2]]) / (540 / 60)
    assert 0.8 < speed < 1.8, speed
    hips = clip.stacked("positions")[:, 0, 1]
    assert 0.75 < hips.mean() < 1.05  # upright, at the capture's hip height
    p = tmp_path / "walk.bvh"
    write_bvh(p, clip_motion(shipped, clip))
    assert len(bvhio.readAsHierarchy(str(p)).Keyframes) == 600


def test_foot_lock_reaches_reachable_targets_and_keeps_the_bones():
    """pose.frame_pose's two-joint IK on random legs: the heel lands on its lock, the
    bones keep their lengths, the foot keeps its world rotation."""
    import torch

    from vinn.motion.rotations import matrix_to_sixd, normalize, quat_to_matrix
    from vinn.motion.skeleton import forward_kinematics
    from vinn.runtime import pose
    g = torch.Generator().manual_seed(0)
    n = 200
    parents = np.array([-1, 0, 1, 2, 3])
    offsets = np.array([[0, 0, 0], [0, 0, 0], [0, -40, 0], [0, -40, 0], [0, -5, 12]], np.float32)
    rot = normalize(torch.randn(n, 5, 4, generator=g, dtype=torch.float64) * 0.3 + torch.tensor([1.0, 0, 0, 0]))
    pos = torch.from_numpy(offsets).double().expand(n, 5, 3).clone()
    grot, gpos = forward_kinematics(tuple(parents), rot, pos)
    target = gpos[:, 3] + 0.5 * (gpos[:, 1] - gpos[:, 3]) * torch.rand(n, 1, generator=g, dtype=torch.float64) \
        + torch.randn(n, 3, generator=g, dtype=torch.float64)
    sixd = matrix_to_sixd(quat_to_matrix(rot)).float().numpy()  # as the network gives them (heading 0)
    r = np.empty((n, 5, 4), np.float32)
    lock = np.zeros((n, 1, 2, 3), np.float32)
    lock[:, 0, 0] = target.numpy()
    weight, on = np.array([[[1.0, 0.0]]] * n, np.float32), np.ones((n, 1, 2), bool)
    contacts = np.array([[1.0, 0.0]] * n, np.float32)  # heel down, toe up: keep the lock
    out = np.empty((n, 5, 3), np.float32)
    pose.frame_pose(0, n, sixd, np.zeros(n, np.float32), r, np.zeros((n, 3), np.float32), contacts,
                    np.zeros(n, np.float32), pose.FootLocks(lock, weight, on, np.ones(n, bool)),
                    pose.Body(offsets, parents, np.array([[1, 2, 3, 4]]), 4.0, math.pi, 1e30, 0.0, 0.005), out)
    assert np.abs(out[:, 3] - target.numpy()).max() < 1e-3
    assert np.allclose(np.linalg.norm(out[:, 2] - out[:, 1], axis=1), 40, atol=1e-3)
    grot2, gpos2 = forward_kinematics(tuple(parents), torch.from_numpy(r).double(), pos)
    assert np.abs(gpos2.numpy() - out).max() < 1e-3  # the positions are the FK of the corrected rotations
    same = (grot2[:, 3] * grot[:, 3]).sum(-1).abs()
    assert (same > 1 - 1e-5).all()  # the foot kept its world rotation


# ------------------------------------------------------------------ motion quality (shipped model)


def _drive(model, ticks, steer, seeds, styles=None):
    """Run avatars for `ticks` frames, `steer(ctl, ids, t)` before each; the frames."""
    ctl = Controller(model)
    ids = ctl.add(seeds=seeds, styles=styles)
    out = []
    for t in range(ticks):
        steer(ctl, ids, t)
        out.append(ctl.tick())
    return ctl, out


def test_sent_rotations_pose_the_body_the_positions_show(shipped):
    """What a client gets is one body: FK of Frame.rotations with the skeleton's offsets from
    the hips lands every joint on Frame.positions, walking, running, turning, in every style."""
    import torch

    from vinn.motion.skeleton import forward_kinematics
    styles = list(shipped.features.styles)
    n = 2 * len(styles)

    def steer(ctl, ids, t):
        ang = np.radians(40) * t / 60 * (np.arange(n) % 2)
        v = np.where(np.arange(n) < len(styles), 1.2, 3.0)[:, None] * np.stack([np.sin(ang), np.cos(ang)], 1)
        ctl.set_controls(ids, velocity=v)

    ctl, frames = _drive(shipped, 240, steer, np.arange(n), styles * 2)
    skel = shipped.skeleton
    off = skel.offsets_tensor() / 100
    gaps = []
    for fr in frames[::7]:
        rot = torch.from_numpy(fr.rotations).double()
        pos = off.expand(n, -1, -1).clone()
        pos[:, 0] = torch.from_numpy(fr.positions[:, 0]).double()
        _, fk = forward_kinematics(skel.parents, rot, pos)
        gaps.append((fk.numpy() - fr.positions).__abs__().max())
    assert max(gaps) < 1e-3


def test_standing_feet_stay_planted_and_a_turn_on_the_spot_still_steps(shipped):
    """Some take codes mark time on the spot while standing (the network lifts a foot 10-14
    cm and sets it back): the feet sent stay planted, ankles within 3 mm over 7 s, 8 seeds;
    a standing avatar told to face 120 degrees turns and steps round."""
    heels = [shipped.skeleton.index(n) for n in shipped.features.foot_joints[::2]]

    def steer(ctl, ids, t):
        if t == 0:
            ctl.set_controls(ids, gait="stand")

    _, frames = _drive(shipped, 480, steer, np.arange(8))
    heel = np.stack([f.positions[:, heels] for f in frames], 1)[:, 60:]  # (8, T, 2, 3)
    assert (heel.max(1) - heel.min(1)).max() < 0.003, (heel.max(1) - heel.min(1)).max(axis=(1, 2))

    def turn(ctl, ids, t):
        if t == 0:
            ctl.set_controls(ids, gait="stand")
        if t == 120:
            ctl.set_controls(ids, facing=math.radians(120))

    _, frames = _drive(shipped, 480, turn, np.arange(4))
    heel = np.stack([f.positions[:, heels] for f in frames], 1)
    assert (_off(np.degrees(frames[-1].heading), 120) < 10).all()
    assert (np.linalg.norm(heel[:, -1] - heel[:, 119], axis=-1).max(1) > 0.15).all()  # it stepped round


def test_an_avatar_told_to_stop_stands_still_and_starts_again(shipped):
    import torch

    from vinn.data.features import foot_contacts
    from vinn.training.evaluation import touch_downs

    def steer(ctl, ids, t):
        if t == 0 or t == 600:
            ctl.set_controls(ids, speed=1.2 if t else 1.1)
        if t == 240:
            ctl.set_controls(ids, velocity=[0.0, 0.0])

    ctl, frames = _drive(shipped, 840, steer, np.arange(4), ["normal", "feminine", "masculine", "youthful"])
    root = np.stack([f.root_position[:, [0, 2]] for f in frames], 1)
    # the stop takes a person's time (max_decel): standing from 1.5 s after the command
    drift = np.linalg.norm(root[:, 600] - root[:, 330], axis=1)
    assert (drift < 0.04).all(), drift  # within 4 cm over 4.5 s of standing (the capture's stands: 1.4 cm in 8 s)
    contacts = np.stack([f.contacts for f in frames], 1) > 0.5
    joints = np.stack([f.positions for f in frames], 1).astype(np.float64) * shipped.features.units_per_metre
    for a in range(4):
        # no steps on the spot, neither in the feet sent nor in the contacts sent: a standing
        # network's contacts waver about 0.5 on planted feet, and the planted feet say which
        shown = foot_contacts(torch.from_numpy(joints[a]), shipped.skeleton, shipped.features)
        assert len([t for t in touch_downs(shown[330:600]) if t > 5]) <= 1
        assert len([t for t in touch_downs(contacts[a, 330:600]) if t > 5]) <= 1
    speed = np.linalg.norm(root[:, 839] - root[:, 720], axis=1) / (119 / 60)
    assert (speed > 0.8).all(), speed  # walking again


def test_commanded_speeds_are_met_and_run_comes_back_to_walk(shipped):
    """Every seed within 7 % from 0.3 m/s (slower than the capture walks: the stride
    shortens the steps) to 3.4 (past where the networks top out: it lengthens them); the
    data's fastest forward run within 16 % (docs/evaluation.md, "Steering")."""
    want = np.array([0.3, 0.8, 1.3, 2.0, 3.0, 3.4, shipped.speed_limit(99.0)])
    seeds = np.repeat(np.arange(3), len(want))

    def steer(ctl, ids, t):
        if t == 0:
            ctl.set_controls(ids, speed=np.tile(want, 3))

    _, frames = _drive(shipped, 900, steer, seeds)
    root = np.stack([f.root_position[:, [0, 2]] for f in frames], 1)
    got = (np.linalg.norm(root[:, 899] - root[:, 600], axis=1) / (299 / 60)).reshape(3, -1)
    err = np.abs(got / want - 1)
    # a jog (2.0) is one, not a 2.8 m/s run
    assert (err[:, :-1] < 0.07).all() and (err[:, -1] < 0.16).all(), got

    def back(ctl, ids, t):
        ctl.set_controls(ids, speed=3.0 if t < 180 else 1.2)

    _, frames = _drive(shipped, 600, back, np.arange(3))
    root = np.stack([f.root_position[:, [0, 2]] for f in frames], 1)
    back_speed = np.linalg.norm(root[:, 599] - root[:, 420], axis=1) / 3
    assert (back_speed < 1.6).all() and abs(back_speed.mean() / 1.2 - 1) < 0.15, back_speed  # a walk again, not a jog


def test_a_standing_avatar_waves_and_returns_to_idle(shipped):
    right, left = shipped.skeleton.index("Hand_R"), shipped.skeleton.index("Hand_L")

    def steer(ctl, ids, t):
        if t == 0:
            ctl.set_controls(ids, gait="stand")
        if t == 60:
            ctl.set_controls(ids, gesture="wave-right", gesture_seconds=3.0)

    _, frames = _drive(shipped, 480, steer, np.arange(3))
    pos = np.stack([f.positions for f in frames], 1)  # (3, T, J, 3)
    head = pos[:, :60, shipped.skeleton.index("Head"), 1].mean()
    assert (pos[:, 90:240, right, 1].max(1) > head - 0.05).all()  # the right hand goes up to the head
    assert (pos[:, :, left, 1].max(1) < 1.2).all()  # the left one stays down
    assert (pos[:, 440:, right, 1].max(1) < pos[:, :60, right, 1].mean(1) + 0.1).all()  # and back at rest


def test_seeds_walk_like_different_people(shipped):
    """Under one command, ten seeds differ in cadence and arm swing as different takes do."""
    from vinn.motion.bvh import format_bvh
    from vinn.training.motion_report import bvh_positions, clip_metrics
    clips = generate(shipped, [ClipSpec(frames=480, gait="walk", seed=s) for s in range(10)])
    m = []
    for c in clips:
        skel, pos = bvh_positions(format_bvh(clip_motion(shipped, c)), shipped.features)
        m.append(clip_metrics(pos[120:], skel, shipped.features))
    assert np.std([r["cadence"] for r in m]) > 2.5 and np.std([r["hand_swing"] for r in m]) > 2.0


def test_a_path_clip_without_a_length_ends_once_the_avatar_has_stopped(shipped):
    clip = generate(shipped, [ClipSpec(frames=None, path=[(0.0, 3.0), (2.0, 5.0)], seed=2)])[0]
    root = clip.stacked("root_position")[:, [0, 2]]
    assert 200 < len(root) < 60 * 30
    assert np.linalg.norm(root[-1] - [2.0, 5.0]) < 0.5
    assert np.linalg.norm(root[-1] - root[-30]) < 0.03  # standing at the end


def test_a_gesture_that_ends_is_pushed_past_off_for_a_while(tiny):
    ctl = Controller(tiny, ControllerConfig(gesture_release=1.0, gesture_release_frames=5))
    ids = ctl.add(seeds=[0, 1])
    k = tiny.features.gestures.index("wave-right")
    ctl.set_controls(ids, gesture="wave-right", gesture_seconds=2 / 60)
    ctl.set_controls(ids[1:], gesture="none")  # the other ends at once, by name
    assert ctl.state["gesture"][1, k] == -1.0
    seen = []
    for _ in range(10):
        ctl.tick()
        seen.append(ctl.state["gesture"][:, k].copy())
    seen = np.array(seen)
    assert seen[0, 0] == 1.0 and seen[2, 0] == -1.0 and seen[-1, 0] == 0.0  # on, pushed off, at rest
    assert seen[-1, 1] == 0.0 and (seen[:, 1] <= 0).all()


# ------------------------------------------------------------------ steering (issue 25)


def test_a_named_gait_moves_at_the_styles_natural_speed_one_or_many(tiny):
    """A crowd sends a gait per avatar (a list): it moves at each style's natural speed, as
    one avatar's gait does."""
    ctl = Controller(tiny)
    ids = ctl.add(seeds=[1, 2, 3], styles=["normal", "elderly", "normal"])
    ctl.set_controls(ids[:1], gait="run")
    ctl.set_controls(ids[1:], gait=["run", "walk"])
    per_frame = tiny.features.units_per_metre / tiny.features.fps
    got = np.linalg.norm(ctl.state["vel_cmd"], axis=1) / per_frame
    want = [min(tiny.natural_speed(s, g), tiny.speed_limit()) for s, g in
            (("normal", "run"), ("elderly", "run"), ("normal", "walk"))]
    assert np.allclose(got, want, rtol=1e-5), (got, want)


def test_a_run_goes_in_as_training_labels_a_run_of_the_speed_asked(tiny):
    """A run named at 1.8 and 2.5 m/s, and a speed alone that asks for a run
    reach the network as the gait training gave runs of that speed (features.gait_from_speed),
    so a jog is asked for as the capture's jogs were labelled (the run share's speed loop
    held still: it moves the share from there)."""
    from vinn.data.features import gait_from_speed
    f = tiny.features
    ctl = Controller(tiny, ControllerConfig(run_share_rate=0.0))
    ids = ctl.add(seeds=[1, 2, 3])
    ctl.set_controls(ids[:1], gait="run", velocity=[0.0, 1.8])
    ctl.set_controls(ids[1:2], gait="run", velocity=[0.0, 2.5])
    ctl.set_controls(ids[2:], velocity=[0.0, 2.0])
    for _ in range(round(3 * f.fps)):
        ctl.tick()
    x = ctl._inputs()
    col = ctl.x_cols.gait + len(f.gaits) * (len(ctl.window.past) - 1)
    got = (
        x[:, col : col + len(f.gaits)] / ctl.settings.x_scale[col : col + len(f.gaits)]
        + ctl.settings.x_mean[col : col + len(f.gaits)]
    )
    want = gait_from_speed(np.array([1.8, 2.5]), f, "run")
    assert f.jog_run_share < 1 and want[0, f.gaits.index("walk")] > 0.2
    assert np.allclose(got[:2], want, atol=0.02), (got, want)
    assert got[2, f.gaits.index("walk")] > 0.2 and got[2, f.gaits.index("run")] > 0.5, got  # a jog, not a sprint


def test_velocity_is_taken_up_at_a_persons_acceleration(tiny):
    ctl = Controller(tiny)
    ids = ctl.add(seeds=[0])
    top = tiny.speed_limit()
    ctl.set_controls(ids, velocity=[0.0, top])
    fps, per_frame = tiny.features.fps, tiny.features.units_per_metre / tiny.features.fps
    speeds = []
    for _ in range(round(1.5 * fps)):
        ctl.tick()
        speeds.append(np.linalg.norm(ctl.state["vel"][0]) / per_frame)
    step = np.diff(speeds) * fps
    assert step.max() <= ctl.cfg.max_accel * 1.001 and abs(speeds[-1] - top) < 1e-4
    ctl.set_controls(ids, velocity=[0.0, -1.0])  # a reversal slows down first, then turns
    for _ in range(round(0.5 * fps)):
        ctl.tick()
    assert ctl.state["vel"][0, 1] > 0 and ctl.state["goal_set"][0] == False  # noqa: E712 - numpy bool


def test_a_sharp_corner_is_turned_into_and_a_reversal_stops_first(tiny):
    """A simulator's corner of 110 degrees is walked round: the velocity turns while keeping
    most of its speed. Past ControllerConfig.reversal_deg the body stops before going back."""
    per_frame = tiny.features.units_per_metre / tiny.features.fps
    for deg, slowest in ((110, 0.6), (150, 0.0)):
        ctl = Controller(tiny)
        ids = ctl.add(seeds=[0])
        ctl.set_controls(ids, velocity=[0.0, 1.5])
        for _ in range(90):
            ctl.tick()
        a = math.radians(deg)
        ctl.set_controls(ids, velocity=[1.5 * math.sin(a), 1.5 * math.cos(a)])
        speeds, dirs = [], []
        for _ in range(60):
            ctl.tick()
            v = ctl.state["vel"][0] / per_frame
            speeds.append(float(np.linalg.norm(v)))
            dirs.append(math.degrees(math.atan2(v[0], v[1])))
        assert abs(dirs[-1] - deg) < 1.0, (deg, dirs[-1])
        if slowest:
            assert min(speeds) > slowest, (deg, min(speeds))
        else:
            assert min(speeds) < 0.05, (deg, min(speeds))


def test_a_gesture_is_refused_for_an_avatar_asked_to_move(tiny):
    from vinn.runtime.requests import RequestError
    ctl = Controller(tiny)
    ids = ctl.add(seeds=[0, 1])
    ctl.set_controls(ids[:1], speed=1.0)
    with pytest.raises(RequestError, match="made standing"):
        ctl.set_controls(ids, gesture="wave-left")
    assert (ctl.state["gesture"] == 0).all()  # nothing changed, for either
    ctl.set_controls(ids[1:], gesture="wave-left")
    ctl.set_controls(ids[1:], speed=1.0)  # setting off ends the gesture
    assert (ctl.state["gesture"][1] <= 0).all()


def _heading_travel(model, velocity, facing, seconds=6.0, seeds=range(8)):
    """Over the last half of `seconds`: each seed's travel direction and speed, and heading."""
    def steer(ctl, ids, t):
        if t == 0:
            ctl.set_controls(ids, velocity=velocity, facing=facing)

    n = round(seconds * model.features.fps)
    _, frames = _drive(model, n, steer, list(seeds))
    root = np.stack([f.root_position[:, [0, 2]] for f in frames], 1)[:, n // 2:]
    d = root[:, -1] - root[:, 0]
    heading = np.degrees(np.stack([f.heading for f in frames], 1)[:, n // 2:].mean(1))
    return np.degrees(np.arctan2(d[:, 0], d[:, 1])), np.linalg.norm(d, axis=1) / ((root.shape[1] - 1) / 60), heading


def _off(a, b):
    return np.abs((np.asarray(a) - b + 180) % 360 - 180)


def test_backwards_and_diagonals_keep_the_facing_and_go_where_asked(shipped):
    """Facing held at 0: a backwards walk and a 30 degree diagonal travel within 10 degrees
    and 10 % of 1 m/s over the last half of 6 s, the body still facing forward."""
    for angle in (180.0, 30.0):
        a = math.radians(angle)
        travel, speed, heading = _heading_travel(shipped, [math.sin(a), math.cos(a)], 0.0)
        assert (_off(travel, angle) < 10).all(), (angle, travel)
        # backwards the median seed falls 12-13 % short (docs/evaluation.md, "Steering")
        assert (np.abs(speed - 1.0) < 0.25).all() and abs(np.median(speed) - 1.0) < 0.15, (angle, speed)
        assert np.median(_off(heading, 0.0)) < 15 and (_off(heading, 0.0) < 45).all(), (angle, heading)


def test_a_side_step_goes_sideways_turning_the_body_no_further_than_it_must(shipped):
    travel, speed, heading = _heading_travel(shipped, [1.0, 0.0], 0.0)
    assert (_off(travel, 90.0) < 10).all(), travel
    assert ((heading > 30) & (heading < 95)).all(), heading  # turned towards the travel, not past it


def test_a_goal_is_walked_to_and_stood_at_facing_as_asked(shipped):
    def steer(ctl, ids, t):
        if t == 30:
            ctl.set_controls(ids, goal=[2.0, 4.0], goal_facing=math.radians(90.0))

    _, frames = _drive(shipped, 900, steer, np.arange(4))
    hips = np.stack([f.positions[:, 0, [0, 2]] for f in frames], 1)
    heading = np.degrees(np.stack([f.heading for f in frames], 1))
    assert (np.linalg.norm(hips[:, -1] - [2.0, 4.0], axis=1) < 0.2).all(), hips[:, -1]
    assert (_off(heading[:, -1], 90.0) < 10).all(), heading[:, -1]
    assert (np.linalg.norm(hips[:, -1] - hips[:, -180], axis=1) < 0.03).all()  # no creep over the last 3 s
