"""The benchmarks as a user runs them: their figures as JSON, and their pictures."""
from __future__ import annotations

import json
import subprocess
import sys


def test_bench_engine_prints_its_figures_and_draws_them(tiny_model_dir, tmp_path):
    png = tmp_path / "engine.png"
    out = subprocess.run([sys.executable, "-m", "service.cli", "bench", "engine", "--model", str(tiny_model_dir),
                          "--avatars", "1,3", "--dtype", "bf16", "--phase-function", "exact,nearest50",
                          "--seconds", "0.05", "--json", "--plot", str(png)],
                         capture_output=True, text=True, timeout=300, check=True).stdout
    r = json.loads(out)
    assert [(row["avatars"], row["phase_function"]) for row in r["results"]] == [
        (1, "exact"), (3, "exact"), (1, "nearest50"), (3, "nearest50")]
    assert all(row["frames_per_s"] > 0 and row["p50_ms"] > 0 for row in r["results"])
    assert set(r["pose_error_cm_vs_fp32_exact"]) == {"bf16/exact", "bf16/nearest50"}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_bench_soak_churns_sessions_and_gives_everything_back(tiny_model_dir, tmp_path):
    """Every kind of session opened and ended many times against a real server: each ends
    with the status it should, and afterwards no session or avatar is left."""
    png = tmp_path / "soak.png"
    out = subprocess.run([sys.executable, "-m", "service.cli", "bench", "soak", "--model", str(tiny_model_dir),
                          "--seconds", "8", "--json", "--plot", str(png)],
                         capture_output=True, text=True, timeout=300, check=True).stdout
    r = json.loads(out)
    assert r["unexpected"] == []
    assert set(r["opened"]) == {"realtime", "lockstep", "crowd", "clip"} and r["opened"]["realtime"] >= 12
    assert {"realtime CANCELLED", "realtime INVALID_ARGUMENT", "realtime OK", "lockstep OK", "clip 200"} <= set(r["endings"])
    assert r["live_sessions_after"] == 0 and r["live_avatars_after"] == 0
    assert r["frames_received"] > 1000 and len(r["samples"]) >= 3
    assert all(s["rss_mb"] > 50 and s["open_fds"] > 0 for s in r["samples"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
