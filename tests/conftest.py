"""Test set-up: no hub, no wandb network, one thread a process, tiny everything."""
import os

os.environ["HF_HUB_OFFLINE"] = "1"  # before timm/open_clip import: no hub retry loop
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")
# One thread in every process the tests start too (CLI runs, sweep workers, DDP ranks inherit it):
# on a busy 2-core machine, or beside a second pytest-xdist worker, two OpenMP threads spin-wait
# for each other and the same tiny run took 7 to 48 s (one thread: 7 s every time, measured).
os.environ["OMP_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"
os.environ.setdefault("N2N_CACHE", os.path.join(os.path.dirname(__file__), "..", ".n2n-cache", "tests"))

import pytest  # noqa: E402
import torch  # noqa: E402

# Tiny models: a second thread only adds barrier waits, and on a busy 2-core machine each op can
# stall for ~100 ms waiting for it (measured).
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.fixture(autouse=True)
def _registry_isolated():
    """A plugin a test registers is gone after it: the registry tests see n2n's own whatever the
    order tests run in (or the worker they land on)."""
    from n2n import registry

    registry.discover()  # the built-ins, once: restoring must not drop them
    saved = {kind: dict(entries) for kind, entries in registry._ENTRIES.items()}
    yield
    for kind, entries in registry._ENTRIES.items():
        entries.clear()
        entries.update(saved.get(kind, {}))
