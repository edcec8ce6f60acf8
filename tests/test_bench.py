"""The engine benchmark as a user runs it: its figures as JSON, and its picture."""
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
