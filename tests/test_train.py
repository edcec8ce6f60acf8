import csv
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from vinn.nets.checkpoint import CheckpointError, load_checkpoint
from vinn.training.train import TakeCodes, coded_takes, lr_at, split_by_clip, style_spreads, train

from conftest import FIXTURES, WALK, tiny_config


def test_split_is_by_clip(small_data):
    tr, va = split_by_clip(small_data.clip, 0.2, 0)
    assert set(small_data.clip[tr]).isdisjoint(set(small_data.clip[va]))
    assert len(tr) + len(va) == len(small_data.x)


def test_style_spreads_leave_out_the_skipped_clips_codes(small_data):
    """Each style's spread is of its own takes' codes, without those of the skipped clips."""
    names = [n.split("/")[-1] for n in small_data.meta["clips"]]
    takes = int(small_data.take.max()) + 1
    module = TakeCodes(takes, 8, coded_takes(small_data))
    with torch.no_grad():
        module.mu.copy_(torch.arange(takes, dtype=torch.float32)[:, None].repeat(1, 8))
    pairs = np.arange(len(small_data.x))
    every = style_spreads(module, small_data, pairs)
    normal = [2 * c + m for c, n in enumerate(names) if "_normal_" in n and "raise-up" not in n for m in (0, 1)]
    assert every["styles"]["normal"]["mean"][0] == pytest.approx(np.mean(normal), rel=1e-5)
    chol = np.asarray(every["styles"]["normal"]["chol"])
    assert np.allclose(chol, np.tril(chol)) and (np.diag(chol) > 0).all()
    assert "active" not in every["styles"]  # its only take is a gesture's: no code of its own
    run = names.index("dataset-2_run_normal_040.bvh")
    skipped = style_spreads(module, small_data, pairs, skip="^dataset-2_run_")
    rest = [t for t in normal if t // 2 != run]
    assert skipped["styles"]["normal"]["mean"][0] == pytest.approx(np.mean(rest), rel=1e-5)
    assert skipped["styles"]["elderly"]["mean"] == every["styles"]["elderly"]["mean"]


def test_learning_rate_restarts_at_10_and_30():
    cfg = tiny_config()
    cfg.train.lr, cfg.train.restart_epochs = 1e-4, (10, 30)
    assert lr_at(0, cfg) == pytest.approx(1e-4)
    assert lr_at(5, cfg) == pytest.approx(0.5e-4)
    assert lr_at(9.999, cfg) < 1e-8 and lr_at(10, cfg) == pytest.approx(1e-4)
    assert lr_at(20, cfg) == pytest.approx(0.5e-4)
    assert lr_at(30, cfg) == pytest.approx(1e-4) and lr_at(40, cfg) < lr_at(35, cfg)


def test_training_writes_checkpoint_curve_and_plot(tiny_model_dir):
    for f in ("model.safetensors", "model.json", "curve.csv", "curve.png", "train_state.pt"):
        assert (tiny_model_dir / f).exists()
    rows = list(csv.DictReader(open(tiny_model_dir / "curve.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert float(rows[1]["train_loss"]) < float(rows[0]["train_loss"])
    assert len(json.loads(rows[0]["sigma"])) == 3  # mean sigma per variational layer
    m = load_checkpoint(tiny_model_dir)
    meta = m.meta
    assert "CC BY-NC 4.0" in meta["licence"] and meta["data_summary"]["clips"] == 6
    assert m.skeleton.names[0] == "Hips" and len(m.skeleton) == 21


def test_resume_continues_from_the_last_epoch(tmp_path, small_data):
    cfg = tiny_config(epochs=3)
    train(cfg, small_data, tmp_path, progress=False, max_epochs=1, log=lambda *_: None)
    first = load_checkpoint(tmp_path).net.state_dict()
    lines = []
    train(cfg, small_data, tmp_path, resume=True, progress=False, log=lines.append)
    assert any("resuming" in ln and "epoch 1" in ln for ln in lines)
    rows = json.loads((tmp_path / "model.json").read_text())["curve"]
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    assert not torch.equal(first["layers.0.weight"], load_checkpoint(tmp_path).net.state_dict()["layers.0.weight"])


def test_loading_refuses_a_mismatched_layout(tmp_path, tiny_model_dir):
    import shutil
    bad = tmp_path / "bad"
    shutil.copytree(tiny_model_dir, bad)
    meta = json.loads((bad / "model.json").read_text())
    meta["x_layout"][0][1] += 1
    (bad / "model.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="x layout"):
        load_checkpoint(bad)
    meta["x_layout"][0][1] -= 1
    meta["config"]["network"]["hidden"] = 64
    (bad / "model.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="weights do not match"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="no model"):
        load_checkpoint("no-such-model")


@pytest.mark.slow
def test_fit_report_cli_prints_json(tiny_model_dir):
    out = subprocess.run([sys.executable, "-m", "vinn", "fit-report", "--model", str(tiny_model_dir),
                          "--data", str(FIXTURES), "--json"], capture_output=True, text=True, check=True)
    r = json.loads(out.stdout)
    assert r["mse"] > 0 and set(r["groups"]) == {"root", "phase", "contacts", "trajectory",
                                                 "joint positions", "velocities", "rotations"}
    assert r["clips"] == 6
    val = subprocess.run([sys.executable, "-m", "vinn", "fit-report", "--model", str(tiny_model_dir),
                          "--data", str(FIXTURES), "--json", "--split", "val"],
                         capture_output=True, text=True, check=True)
    assert json.loads(val.stdout)["clips"] == 1


@pytest.mark.slow
def test_fit_report_reads_clips_of_unknown_styles_and_contents(tiny_model_dir, tmp_path):
    """Another folder's names: unknown ones are reported and left out, or mapped on request."""
    import shutil
    shutil.copy(WALK, tmp_path / WALK.name)
    shutil.copy(WALK, tmp_path / "dataset-2_walk_robotic_001.bvh")
    shutil.copy(WALK, tmp_path / "dataset-2_dance_normal_001.bvh")
    cmd = [sys.executable, "-m", "vinn", "fit-report", "--model", str(tiny_model_dir), "--data", str(tmp_path),
           "--json"]
    r = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
    assert r["clips"] == 1 and sorted(e["clip"] for e in r["excluded"]) == [
        "dataset-2_dance_normal_001.bvh", "dataset-2_walk_robotic_001.bvh"]
    assert any("style 'robotic'" in e["reason"] for e in r["excluded"])
    mapped = json.loads(subprocess.run(cmd + ["--map-style", "robotic=active", "--map-content", "dance=walk"],
                                       capture_output=True, text=True, check=True).stdout)
    assert mapped["clips"] == 3 and mapped["excluded"] == []
    text = subprocess.run(cmd[:-1], capture_output=True, text=True, check=True).stdout
    assert "left out 2 clips" in text
    bad = subprocess.run(cmd + ["--map-style", "happy"], capture_output=True, text=True)
    assert bad.returncode != 0 and "NAME=KNOWN_NAME" in bad.stderr


@pytest.mark.slow
def test_cli_train_and_preprocess(tmp_path):
    feats = tmp_path / "f.npz"
    subprocess.run([sys.executable, "-m", "vinn", "preprocess", str(FIXTURES), "-o", str(feats),
                    "--workers", "1"], check=True, capture_output=True)
    cfg = tmp_path / "c.toml"
    cfg.write_text('name = "cli"\n[network]\nhidden = 16\n[train]\nepochs = 1\nbatch_size = 128\n'
                   'validation_fraction = 0.2\n')
    r = subprocess.run([sys.executable, "-m", "vinn", "train", "--config", str(cfg), "--data",
                        str(feats), "--out", str(tmp_path / "m")], capture_output=True, text=True, check=True)
    assert "epoch 1" in r.stdout
    assert load_checkpoint(tmp_path / "m").name == "cli"


@pytest.mark.slow
def test_torchrun_two_processes_follow_the_one_process_curve(tmp_path, small_data):
    """`vinn train` under torchrun (gloo, two processes) on the same global batch: the curve
    within the spread that another seed gives one process, and the two processes' weights
    one model at the end."""
    feats = tmp_path / "f.npz"
    small_data.save(feats)

    def run(name: str, seed: int, processes: int = 1) -> tuple[list[float], str]:
        cfg = tmp_path / f"{name}.toml"
        cfg.write_text(f'name = "{name}"\n[network]\nhidden = 32\n[train]\nepochs = 3\nbatch_size = 64\nlr = 1e-3\n'
                       f'validation_fraction = 0.2\nrestart_epochs = []\nseed = {seed}\nthreads = 1\n')
        launch = (
            [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(processes), "-m"]
            if processes > 1
            else [sys.executable, "-m"]
        )
        r = subprocess.run([*launch, "vinn.tools.cli", "train", "--config", str(cfg), "--data", str(feats),
                            "--out", str(tmp_path / name)], capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        return [float(row["val_loss"]) for row in csv.DictReader(open(tmp_path / name / "curve.csv"))], r.stdout

    one, _ = run("one", 0)
    other_seed, _ = run("seed1", 1)
    two, out = run("two", 0, processes=2)
    assert "2 processes, parameters at most 0 from rank 0's" in out, out
    assert out.count("epoch 3:") == 1  # rank 0 alone logs
    spread = max(abs(a - b) for a, b in zip(one, other_seed))
    assert len(two) == 3 and two[-1] < two[0]
    assert all(abs(a - b) <= max(2 * spread, 0.03 * a) for a, b in zip(one, two)), (one, two, other_seed)
