"""Shared fixtures: real dataset clips, a tiny model trained on them once per run, and a
real server of it."""
from __future__ import annotations

import functools
import inspect
from pathlib import Path

import pytest

from vinn.config import ModelConfig, NetworkConfig, TrainConfig
from vinn.data.dataset import Dataset, preprocess

FIXTURES = Path(__file__).parent / "fixtures" / "bvh"
WALK = FIXTURES / "dataset-2_walk_normal_001.bvh"
RUN = FIXTURES / "dataset-2_run_normal_040.bvh"
TURN = FIXTURES / "dataset-2_walk-turn-left_normal_003.bvh"
RAISE = FIXTURES / "dataset-2_raise-up-left-hand_active_001.bvh"
JOG = FIXTURES.parent / "bvh-dataset-1" / "dataset-1_run_sad_001.bvh"


def same_motion(a, b) -> bool:
    """Bit for bit where the run-time dtype is bf16 (oneDNN's native kernels: a row's bits
    do not depend on its batch); fp32 products change with the batch size in the last bits
    (after 120 ticks a walk was 0.4 um from itself alone), so within 10 um there."""
    import numpy as np

    from vinn.runtime.phase_table import run_dtype
    return np.array_equal(a, b) if run_dtype("auto") == "bf16" else np.allclose(a, b, rtol=0, atol=1e-5)


@pytest.fixture(scope="session")
def fixture_dir() -> Path:
    return FIXTURES


@pytest.fixture(scope="session")
def small_data() -> Dataset:
    return preprocess(FIXTURES, workers=1, progress=False)


def tiny_config(name: str = "tiny", kind: str = "vinn", variational=(1, 2, 3), epochs: int = 2) -> ModelConfig:
    return ModelConfig(name=name, network=NetworkConfig(kind=kind, variational=variational, hidden=32),
                       train=TrainConfig(epochs=epochs, batch_size=64, lr=1e-3, validation_fraction=0.2,
                                         restart_epochs=(1,), threads=1, style_code_spreads=True))


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory, small_data) -> Path:
    from vinn.training.train import train

    out = tmp_path_factory.mktemp("tiny")
    train(tiny_config(), small_data, out, progress=False, log=lambda *_: None)
    return out


@pytest.fixture(scope="module")
def server(tiny_model_dir):
    """A real `vinn serve` of the tiny model with small limits, one per test module. Its idle
    timeout is short for the tests that free what a session left, and long enough that a
    client lagging behind frames already sent (a loaded machine) is not taken for idle."""
    from serving import Server
    s = Server(tiny_model_dir, "--idle-timeout-s", "10", "--max-sessions", "12", "--max-avatars", "250",
               "--realtime-reserve-sessions", "0", "--realtime-reserve-avatars", "0",  # limits tested as given
               "--max-request-seconds", "640")  # BIG_CLIPS
    yield s
    s.terminate()


@functools.cache
def _calls_server(func) -> bool:
    try:
        return "Server(" in inspect.getsource(func)
    except (OSError, TypeError):
        return False


def _starts_server(item: pytest.Item) -> bool:
    """Whether a test starts a real server (serving.Server), itself or through a fixture."""
    info = getattr(item, "_fixtureinfo", None)
    fixtures = [d.func for defs in info.name2fixturedefs.values() for d in defs] if info else []
    return any(_calls_server(f) for f in [getattr(item, "function", None), *fixtures] if f is not None)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The `server` lane: marked here from what a test uses, so that no test can forget it."""
    for item in items:
        if _starts_server(item):
            item.add_marker(pytest.mark.server)
