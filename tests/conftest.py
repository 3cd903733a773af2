"""Test set-up: no hub, no wandb network, two threads, tiny everything."""
import os

os.environ["HF_HUB_OFFLINE"] = "1"  # before timm/open_clip import: no hub retry loop
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")
os.environ.setdefault("N2N_CACHE", os.path.join(os.path.dirname(__file__), "..", ".n2n-cache", "tests"))

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(2)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
