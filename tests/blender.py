"""Blender for the tests: its bpy from PyPI in a Python of its own, as a user's Blender
would import what the service writes."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path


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
