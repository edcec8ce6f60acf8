import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from vinn.motion.bvh import BVHError, format_bvh, parse_bvh, read_bvh, write_bvh
from vinn.motion.rotations import quat_mul

from conftest import RUN, TURN, WALK


@pytest.mark.parametrize("path", [WALK, RUN, TURN])
def test_round_trip_keeps_global_positions(path, tmp_path):
    m = read_bvh(path)
    out = tmp_path / "out.bvh"
    write_bvh(out, m)
    m2 = read_bvh(out)
    assert m2.frames == m.frames and m2.frame_time == m.frame_time
    # joint_Root is a static placeholder in the data; the written root carries the motion
    err = (m.global_positions()[:, 1:] - m2.global_positions()[:, 1:]).abs().max()
    assert err < 1e-3, f"{err} cm"


def test_written_file_follows_compatibility_rules(tmp_path):
    text = format_bvh(read_bvh(WALK))
    lines = text.splitlines()
    chans = [ln.split() for ln in lines if ln.strip().startswith("CHANNELS")]
    assert chans[0][1] == "6" and all(c[1] == "3" for c in chans[1:])
    assert sum(1 for ln in lines if ln.strip().startswith("ROOT")) == 1
    leaves = sum(1 for ln in lines if ln.strip() == "End Site")
    assert leaves == 5  # head, hands, toes
    frames = int(next(ln for ln in lines if ln.startswith("Frames:")).split()[1])
    data = lines[lines.index(next(ln for ln in lines if ln.startswith("Frame Time:"))) + 1:]
    assert frames == len(data) == read_bvh(WALK).frames


def test_independent_parser_agrees_with_our_fk(tmp_path):
    bvhio = pytest.importorskip("bvhio")
    m = read_bvh(WALK)
    out = tmp_path / "walk.bvh"
    write_bvh(out, m)
    ours = read_bvh(out).global_positions().numpy()
    root = bvhio.readAsHierarchy(str(out))
    joints = [j for j, _, _ in root.layout()]
    assert [j.Name for j in joints] == list(m.skeleton.names)
    for f in (0, m.frames // 2, m.frames - 1):
        root.loadPose(f)
        theirs = np.array([list(j.PositionWorld) for j in joints])
        assert np.abs(theirs - ours[f]).max() < 1e-2  # bvhio computes in float32


MIXED = """HIERARCHY
ROOT hip
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
  JOINT knee
  {
    OFFSET 0 -10 0
    CHANNELS 6 Zrotation Yrotation Xrotation Xposition Yposition Zposition
    End Site
    {
      OFFSET 0 -5 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333333
1 2 3 10 20 30 40 50 60 0 -12 0
0 0 0 0 0 0 0 0 0 1 -10 1
"""


def test_any_channel_order_and_positions_on_any_joint():
    m = parse_bvh(MIXED)
    g = m.global_positions().numpy()
    r_hip = Rotation.from_euler("YXZ", [10, 20, 30], degrees=True)
    assert np.allclose(g[0, 1], np.array([1, 2, 3]) + r_hip.apply([0, -12, 0]), atol=1e-9)
    assert np.allclose(g[1, 1], [1, -10, 1])
    r_knee = Rotation.from_euler("ZYX", [40, 50, 60], degrees=True)
    ref = (r_hip * r_knee).as_quat()[[3, 0, 1, 2]]
    gq = quat_mul(m.rotations[0, 0], m.rotations[0, 1]).numpy()
    assert np.allclose(np.abs(gq @ ref), 1.0, atol=1e-9)
    assert m.skeleton.end_sites == {1: (0.0, -5.0, 0.0)}


def _broken(text: str, tmp_path, name="bad.bvh"):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(BVHError) as e:
        read_bvh(p)
    return str(e.value)


def test_malformed_files_name_file_and_line(tmp_path):
    good = WALK.read_text()
    lines = good.splitlines()
    motion_at = lines.index("MOTION")
    # truncated in the hierarchy
    msg = _broken("\n".join(lines[:40]), tmp_path)
    assert "bad.bvh:40" in msg and "ends early" in msg
    # a data line with a missing value
    bad = lines.copy()
    bad[motion_at + 5] = " ".join(bad[motion_at + 5].split()[:-1])
    msg = _broken("\n".join(bad), tmp_path)
    assert f"bad.bvh:{motion_at + 6}:" in msg and "values" in msg
    # a non-number
    bad = lines.copy()
    vals = bad[motion_at + 7].split()
    vals[3] = "abc"
    bad[motion_at + 7] = " ".join(vals)
    msg = _broken("\n".join(bad), tmp_path)
    assert f"bad.bvh:{motion_at + 8}:" in msg and "'abc'" in msg
    # NaN
    vals[3] = "nan"
    bad[motion_at + 7] = " ".join(vals)
    msg = _broken("\n".join(bad), tmp_path)
    assert f"bad.bvh:{motion_at + 8}:" in msg and "finite" in msg
    # truncated data: fewer lines than Frames says
    msg = _broken("\n".join(lines[:-3]), tmp_path)
    assert "frames" in msg and "bad.bvh" in msg
    # a wrong channel count in the header
    bad = good.replace("CHANNELS 6 Xposition", "CHANNELS 5 Xposition", 1)
    msg = _broken(bad, tmp_path)
    assert "bad.bvh:" in msg


def test_several_files_read_alike(fixture_dir):
    ms = [read_bvh(p) for p in sorted(fixture_dir.glob("*.bvh"))]
    assert len(ms) == 6 and len({m.skeleton.names for m in ms}) == 1
    assert all(torch.isfinite(m.global_positions()).all() for m in ms)
