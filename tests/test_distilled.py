"""The distilled crowd tier: its run-time pass is its training pass, distillation learns a
teacher's outputs (a tiny VINN on real clips), and the student serves beside its teacher
as a level of detail over gRPC and REST (a real server)."""
from __future__ import annotations

import io

import httpx
import numpy as np
import pytest
import torch

from vinn.config import ControllerConfig, NetworkConfig
from vinn.gen.vinn.v1 import vinn_pb2 as pb
from vinn.nets.checkpoint import load_checkpoint
from vinn.nets.distilled import DistilledNetwork
from vinn.runtime.controller import Controller, lod_mismatch
from vinn.runtime.distilled_pass import DistilledPass

from conftest import same_motion, tiny_config
from serving import Server, Stream, advance, control, start


def test_the_run_time_pass_is_the_training_pass_and_a_row_its_own():
    net = DistilledNetwork(40, 30, NetworkConfig(kind="distilled", hidden=24, harmonics=3, eps_rank=5,
                                                 eps_width=48)).eval()
    g = torch.Generator().manual_seed(0)
    x, phase, eps = (
        torch.randn(200, 40, generator=g),
        torch.rand(200, generator=g) * 6.3,
        torch.randn(200, 48, generator=g),
    )
    want = net(x, phase, eps)
    fp32 = DistilledPass(net, torch.float32)
    assert torch.allclose(fp32.forward(x, phase, eps), want, atol=1e-5)
    assert torch.allclose(fp32.forward(x, phase, None), net(x, phase, None), atol=1e-5)  # the mean: eps 0
    bf16 = DistilledPass(net, torch.bfloat16)
    y = bf16.forward(x, phase, eps)
    assert (y - want).abs().max() < 0.05 * want.abs().max()
    if bf16.tables[0].packed:  # oneDNN's packed kernel: one row alone gets the bits it gets in a crowd
        assert torch.equal(bf16.forward(x[7:8], phase[7:8], eps[7:8]), y[7:8])
    assert net.flops_per_frame() == 2 * (48 * 5 + (40 + 6 + 5) * 24 + 24 * 24 + 24 * 30)


def test_the_fk_gap_is_nil_on_the_capture_and_grows_with_a_turned_joint(small_data, tiny_model_dir):
    """The consistency term reads the outputs as the capture writes them: its own positions
    are the FK of its rotations (a gap of rounding), and a turned knee opens one."""
    from vinn.training.distill import FkGap
    teacher = load_checkpoint(tiny_model_dir)
    gap = FkGap(teacher)
    s = teacher.stats
    y = (torch.from_numpy(small_data.y[::50]) - s["y_mean"]) / s["y_std"]
    assert float(gap(y)) < 1e-4
    rot = teacher.y_layout.slice("joint_rot")
    knee = teacher.skeleton.index("LowerLeg_L")
    turned = y * s["y_std"] + s["y_mean"]
    turned[:, rot.start + 6 * knee:rot.start + 6 * knee + 6] = torch.tensor([0.0, 1, 0, 1, 0, 0])  # 90 degrees off
    assert float(gap((turned - s["y_mean"]) / s["y_std"])) > 100 * float(gap(y))


@pytest.fixture(scope="module")
def student_dir(tmp_path_factory, small_data, tiny_model_dir):
    """The tiny model distilled for two epochs (the second with rollout states)."""
    from vinn.training.distill import distill
    out = tmp_path_factory.mktemp("tiny-distilled")
    cfg = tiny_config("tiny-distilled", kind="distilled", variational=())
    cfg.network = NetworkConfig(kind="distilled", variational=(), hidden=32, harmonics=2, eps_rank=8, eps_width=284)
    cfg.train.teacher, cfg.train.rollout_share, cfg.train.fk_weight = "tiny", 0.3, 1.0
    cfg.train.output_weights = {"joint_rot": 2.0}
    distill(cfg, small_data, load_checkpoint(tiny_model_dir), out, progress=False, log=lambda *_: None)
    return out


@pytest.mark.slow
def test_distillation_learns_the_teacher_and_resumes(student_dir, small_data, tiny_model_dir):
    student, teacher = load_checkpoint(student_dir), load_checkpoint(tiny_model_dir)
    curve = student.meta["curve"]
    assert [r["epoch"] for r in curve] == [1, 2]
    assert curve[1]["val_loss"] < curve[0]["val_loss"]  # nearer the teacher after a second epoch
    assert curve[0]["rollout_states"] == 0 and curve[1]["rollout_states"] > 1000
    assert student.meta["distilled_from"] == "tiny" and student.meta["take_code"] == teacher.meta["take_code"]
    assert student.flops_per_frame() < teacher.flops_per_frame()
    assert lod_mismatch(teacher, student) == ""
    # the same seed draws the same take code and eps on both networks
    both = Controller(teacher, ControllerConfig(), (student,))
    ids = both.add([5, 5], models=["tiny", "tiny-distilled"])
    st = both.state
    assert np.array_equal(st["code"][0], st["code"][1]) and np.array_equal(st["eps"][0], st["eps"][1])
    from vinn.training.distill import distill
    lines = []
    cfg = student.config
    cfg.train.epochs = 3
    distill(cfg, small_data, teacher, student_dir, resume=True, progress=False, log=lines.append)
    assert lines[0] == "resuming tiny-distilled after epoch 2" and len(load_checkpoint(student_dir).meta["curve"]) == 3
    assert ids.tolist() == [0, 1]


def test_a_student_alone_and_in_a_crowd_moves_alike(student_dir):
    student = load_checkpoint(student_dir)
    alone, crowd = Controller(student), Controller(student)
    a, c = alone.add([3]), crowd.add(np.arange(70))
    alone.set_controls(a, speed=1.2)
    crowd.set_controls(c, speed=1.2)
    for _ in range(40):
        fa, fc = alone.tick(), crowd.tick()
    assert same_motion(fa.rotations[0], fc.rotations[3]) and np.isfinite(fc.positions).all()


@pytest.fixture(scope="module")
def lod_server(tiny_model_dir, student_dir):
    s = Server(tiny_model_dir, "--models", str(student_dir), "--max-sessions", "8")
    yield s
    s.terminate()


def test_the_student_is_served_as_its_teachers_level_of_detail(lod_server):
    models = {m["name"]: m for m in httpx.get(lod_server.url + "/models").json()["models"]}
    assert models["tiny-distilled"]["lod_group"] == "tiny"
    assert models["tiny-distilled"]["mflop_per_frame"] < models["tiny"]["mflop_per_frame"]
    st = Stream(lod_server.stub.Avatar, start(5, model="tiny-distilled"))
    assert next(st.responses).WhichOneof("kind") == "header"
    st.send(control(speed=1.2))
    st.send(advance(30))
    frames = [next(st.responses).frame for _ in range(30)]
    st.send(control(model="tiny"))  # moves live onto the teacher
    st.send(advance(30))
    frames += [next(st.responses).frame for _ in range(30)]
    st.close()
    z = [f.root_position.z for f in frames]
    assert z[-1] > z[0] and abs(z[30] - z[29]) < 0.1
    r = httpx.post(lod_server.url + "/clips", json={"model": "tiny-distilled", "seconds": 2, "gait": "walk", "seed": 4},
                   timeout=60)
    assert r.status_code == 200, r.text
    assert io.StringIO(r.text).readline().strip() == "HIERARCHY"
    listed = lod_server.stub.ListModels(pb.ListModelsRequest()).models
    assert {m.name: m.lod_group for m in listed}["tiny-distilled"] == "tiny"
