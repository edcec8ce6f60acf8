"""The third-party tools the tests judge output with, installed on first use in the
user's cache: Blender's bpy (PyPI), and npm packages (the Khronos glTF validator, three.js)."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def blender_python() -> Path | None:
    """A Python with Blender's bpy (PyPI), made on first use in the user's cache (some 1.6 GB;
    None where the registry or Blender's libraries are missing)."""
    env = Path.home() / ".cache" / "vinn-test-bpy"
    py = env / "bin" / "python"
    if not py.exists():
        r = subprocess.run([shutil.which("python3.11") or shutil.which("python3"), "-m", "venv", str(env)],
                           capture_output=True, timeout=120)
        if r.returncode != 0:
            return None
        r = subprocess.run([str(py), "-m", "pip", "install", "-q", "bpy==4.2.0"], capture_output=True, timeout=900)
        if r.returncode != 0:
            shutil.rmtree(env, ignore_errors=True)
            return None
    if subprocess.run([str(py), "-c", "import bpy"], capture_output=True, timeout=120).returncode != 0:
        return None
    return py


def npm_modules(package: str) -> Path | None:
    """The node_modules holding an npm package, installed on first use (None without node
    or a registry)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if not (node and npm):
        return None
    mods = Path.home() / ".cache" / f"vinn-test-{package}"
    if not (mods / "node_modules" / package).exists():
        mods.mkdir(parents=True, exist_ok=True)
        r = subprocess.run([npm, "install", "--silent", "--no-audit", "--no-fund", "--prefix", str(mods), package],
                           capture_output=True, timeout=300)
        if r.returncode != 0:
            return None
    return mods / "node_modules"


def validate_glb(data: bytes, tmp: Path) -> dict:
    """The Khronos glTF validator's report on a GLB (skips the test without node and npm)."""
    mods = npm_modules("gltf-validator")  # the Khronos glTF validator
    if mods is None:
        pytest.skip("node and npm (for the Khronos glTF validator) are not here")
    f = tmp / "clip.glb"
    f.write_bytes(data)
    out = subprocess.run(
        [shutil.which("node"), str(ROOT / "tests" / "gltf_validate.js"), str(f)],
        capture_output=True,
        text=True,
        timeout=120,
        env={"NODE_PATH": str(mods), "PATH": str(Path(shutil.which("node")).parent)},
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)
