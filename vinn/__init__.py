"""The motion model. Importing it first makes sure numba has a cache it can write."""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


def _writable(d: Path) -> bool:
    try:
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=d):
            return True
    except OSError:
        return False


def _numba_cache() -> None:
    """Numba caches compiled kernels beside the sources or in NUMBA_CACHE_DIR and refuses
    to compile a cached kernel at all where it can write neither ("no locator available"):
    a read-only root filesystem, or another uid than the image was built with. Then the
    cache is copied to a temporary directory that this process can write (its kernels
    still load from there) or, with nothing to copy, compiled into one. Set before numba
    is imported, as numba reads it once."""
    given = os.environ.get("NUMBA_CACHE_DIR")
    if given is None and _writable(Path(__file__).parent / "__pycache__"):
        return
    if given is not None and _writable(Path(given)):
        return
    scratch = Path(tempfile.gettempdir()) / f"vinn-numba-{os.getuid() if hasattr(os, 'getuid') else 'user'}"
    if given is not None and Path(given).is_dir() and not scratch.exists():
        shutil.copytree(given, scratch, dirs_exist_ok=True)
    scratch.mkdir(parents=True, exist_ok=True)
    os.environ["NUMBA_CACHE_DIR"] = str(scratch)


_numba_cache()
