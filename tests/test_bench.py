"""The benchmarks as a user runs them: their figures as JSON, and their pictures."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_bench_engine_prints_its_figures_and_draws_them(tiny_model_dir, tmp_path):
    png, record = tmp_path / "engine.png", tmp_path / "bench_engine.json"
    out = subprocess.run([sys.executable, "-m", "vinn", "bench", "engine", "--model", str(tiny_model_dir),
                          "--avatars", "1,3", "--dtype", "bf16", "--phase-function", "exact,nearest50",
                          "--seconds", "0.05", "--json", "--plot", str(png), "--record", str(record)],
                         capture_output=True, text=True, timeout=300, check=True).stdout
    r = json.loads(out)
    kept = json.loads(record.read_text())  # the same figures, and the run that made them
    assert kept["results"] == r["results"] and kept["run"]["command"].startswith("vinn bench engine --model")
    assert "--record" not in kept["run"]["command"] and {"date", "commit", "machine"} <= set(kept["run"])
    assert [(row["avatars"], row["phase_function"]) for row in r["results"]] == [
        (1, "exact"), (3, "exact"), (1, "nearest50"), (3, "nearest50")]
    assert all(row["frames_per_s"] > 0 and row["p50_ms"] > 0 for row in r["results"])
    assert set(r["pose_error_cm_vs_fp32_exact"]) == {"bf16/exact", "bf16/nearest50"}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


@pytest.mark.slow
def test_bench_soak_churns_sessions_and_gives_everything_back(tiny_model_dir, tmp_path):
    """Every kind of session opened and ended many times against a real server: each ends
    with the status it should, and afterwards no session or avatar is left."""
    png = tmp_path / "soak.png"
    out = subprocess.run([sys.executable, "-m", "vinn", "bench", "soak", "--model", str(tiny_model_dir),
                          "--seconds", "8", "--json", "--plot", str(png)],
                         capture_output=True, text=True, timeout=300, check=True).stdout
    r = json.loads(out)
    assert r["unexpected"] == []
    assert set(r["opened"]) == {"realtime", "lockstep", "crowd", "clip"} and r["opened"]["realtime"] >= 12
    ends = {"realtime CANCELLED", "realtime INVALID_ARGUMENT", "realtime OK", "lockstep OK", "clip 200"}
    assert ends <= set(r["endings"])
    assert r["live_sessions_after"] == 0 and r["live_avatars_after"] == 0
    assert r["frames_received"] > 1000 and len(r["samples"]) >= 3
    assert all(s["rss_mb"] > 50 and s["open_fds"] > 0 for s in r["samples"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_bench_peers_runs_the_same_network_on_every_runtime(tiny_model_dir, tmp_path):
    """`vinn export-onnx` writes a graph that ONNX Runtime and OpenVINO run to the network's
    output, and `vinn bench peers` times the engine beside them, with the GEMM peak."""
    import numpy as np
    import onnxruntime as ort
    import openvino as ov
    import torch

    from vinn.nets.checkpoint import load_checkpoint
    from vinn.nets.onnx_export import example_inputs, reference
    from vinn.nets.phase_function import catmull_rom_weights, catmull_rom_weights_graph

    phase = torch.linspace(-7, 14, 997)
    assert torch.allclose(catmull_rom_weights_graph(phase), catmull_rom_weights(phase), atol=1e-5)
    path = tmp_path / "tiny.onnx"
    out = subprocess.run([sys.executable, "-m", "vinn", "export-onnx", "--model", str(tiny_model_dir),
                          "-o", str(path)], capture_output=True, text=True, timeout=300, check=True).stdout
    assert "ONNX Runtime's output within" in out, out
    model = load_checkpoint(tiny_model_dir)
    inputs = example_inputs(model, 33, seed=5)
    want = reference(model, inputs)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert np.abs(sess.run(None, {i.name: inputs[i.name] for i in sess.get_inputs()})[0] - want).max() < 1e-4
    vino = ov.Core().compile_model(str(path), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    got = vino({next(iter(i.get_names() & set(inputs))): inputs[next(iter(i.get_names() & set(inputs)))]
                for i in vino.inputs})[vino.outputs[0]]
    assert np.abs(got - want).max() < 1e-4
    r = json.loads(subprocess.run([sys.executable, "-m", "vinn", "bench", "peers", "--model", str(tiny_model_dir),
                                   "--avatars", "1,5", "--seconds", "0.05", "--json"],
                                  capture_output=True, text=True, timeout=300, check=True).stdout)["results"]
    runners = {row["runner"].split(" (")[0] for row in r}
    assert {"engine tick", "engine network", "onnxruntime", "openvino", "pytorch eager"} <= runners, runners
    for n in (1, 5):
        rows = [row for row in r if row["avatars"] == n]
        assert max(row["of_best"] for row in rows) == 1.0 and all(row["avatar_frames_per_s"] > 0 for row in rows)
    assert sum(row["runner"].startswith("GEMM") for row in r) == 2
    some = json.loads(subprocess.run([sys.executable, "-m", "vinn", "bench", "peers", "--model", str(tiny_model_dir),
                                      "--avatars", "1", "--seconds", "0.05", "--runners", "engine,onnxruntime",
                                      "--gap-ms", "1", "--block", "3", "--json"],
                                     capture_output=True, text=True, timeout=300, check=True).stdout)["results"]
    assert {row["runner"] for row in some if row["avatars"] == 1} == {"engine tick", "engine network", "onnxruntime"}
