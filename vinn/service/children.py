"""The server's worker processes (clip workers, the rig reader) end when the server does.

However the server ends (SIGKILL, the OOM killer, os._exit while starting), a worker
must not live on holding its memory and the server's stderr: a pool worker holds both
ends of its job queue's pipe, so it never reads an EOF that would tell it."""
from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time


def exit_with(server: int) -> None:
    """In a worker: end this process once `server` (the pid the server passed, not this
    process's parent at the time of the call, which is init if the server is already gone)
    is no longer its parent."""
    def watch() -> None:
        while os.getppid() == server:
            time.sleep(1.0)
        os._exit(0)
    threading.Thread(target=watch, daemon=True, name="vinn-exit-with-server").start()


def kill_all() -> None:
    """In the server: kill its worker processes now (a stop before it serves)."""
    for p in mp.active_children():
        p.kill()
