"""The frozen-feature cache: computed once, reused (also by another process), invalidated by each
of its inputs, refused for trainable encoders; and its attachment in the DataModule."""
from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from n2n.ingest import gnm
from n2n.data.cache import FeatureTable, feature_provider, frozen_features
from n2n.data.datamodule import N2NDataModule
from n2n.data.dataset import GNMDataset
from n2n.models.encoders import HashedBagOfWords, TinyCNN

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("N2N_CACHE", str(tmp_path / "cache"))


@pytest.fixture
def root(tmp_path) -> Path:
    root = tmp_path / "ds"
    rng = np.random.default_rng(0)
    names = ["a", "b", "c"]
    for name in names:
        frames = [rng.integers(0, 255, (16, 16, 3), dtype=np.uint8) for _ in range(9)]
        gnm.write_trajectory(root, name, np.cumsum(rng.normal(size=(9, 2)), 0), np.zeros(9), frames)
    gnm.write_splits(root, {"train": names[:2], "test": names[2:]})
    (root / "narrations.jsonl").write_text("".join(
        json.dumps({"traj": t, "frame": f, "text": f"person on the {side}"}) + "\n"
        for t, f, side in [("a", 2, "left"), ("a", 3, "left"), ("b", 4, "right")]))
    return root


def cnn(seed: int = 0, out_dim: int = 8) -> TinyCNN:
    torch.manual_seed(seed)
    return TinyCNN(channels=(4, 8), out_dim=out_dim, frozen=True)


class Counting:
    """Counts an encoder's forward calls."""

    def __init__(self, encoder: nn.Module):
        self.calls = 0
        forward = encoder.forward

        def counted(*a, **k):
            self.calls += 1
            return forward(*a, **k)

        encoder.forward = counted


class FakeVision(nn.Module):
    """A frozen encoder whose weights digest a test can set."""

    modality = "vision"

    def __init__(self, digest: str):
        super().__init__()
        self.frozen, self.digest = True, digest
        self.proj = nn.Linear(3, 4)
        self.proj.requires_grad_(False)

    def cache_identity(self) -> dict:
        return {"class": "FakeVision", "config": {}, "weights": self.digest}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x.float().mean(dim=(-1, -2)))


def test_vision_features_match_the_encoder(root):
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    enc = cnn()
    table = frozen_features(enc, plugin, "train", "vision", batch_size=5, dtype="float32")
    ds = plugin.split("train")
    assert isinstance(table, FeatureTable) and len(table) == ds.num_frames == 18 and table.dim == 8
    with torch.no_grad():
        direct = enc(ds.frames(np.arange(18)).unsqueeze(1))[:, 0]
    torch.testing.assert_close(table[np.arange(18)], direct, atol=1e-5, rtol=1e-5)
    assert table[torch.tensor([3, 4])].dtype == torch.float32
    half = frozen_features(enc, plugin, "train", "vision", batch_size=7)  # float16 by default
    assert half.array.dtype == np.float16 and half.key != table.key
    torch.testing.assert_close(half[np.arange(18)], direct, atol=2e-2, rtol=2e-2)


def test_text_features_cover_every_frame(root):
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    enc = HashedBagOfWords(buckets=64, out_dim=6, frozen=True)
    counter = Counting(enc)
    table = frozen_features(enc, plugin, "train", batch_size=2)  # modality from the encoder
    assert table.modality == "text" and len(table) == 18
    assert counter.calls == 2  # three distinct texts (two narrations and None), two per batch
    with torch.no_grad():
        expect = enc(["person on the left", None, "person on the right"])
    torch.testing.assert_close(table[[2, 3, 0, 9 + 4]], expect[[0, 0, 1, 2]], atol=1e-3, rtol=1e-3)


def test_reused_on_later_calls(root, tmp_path):
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    enc = cnn()
    first = frozen_features(enc, plugin, "train")
    counter = Counting(enc)
    again = frozen_features(enc, GNMDataset(val_fraction=0, root=str(root), context=3, goal="random"), "train")
    assert counter.calls == 0 and again.key == first.key  # loading params don't change pixel features
    folder = tmp_path / "cache" / "features"
    assert (folder / f"{first.key}.npy").is_file() and (folder / f"{first.key}.json").is_file()
    assert not [p for p in folder.iterdir() if ".tmp" in p.name]
    meta = json.loads((folder / f"{first.key}.json").read_text())
    assert meta["shape"] == [18, 8] and meta["identity"]["encoder"]["class"] == "TinyCNN"


def test_reused_across_processes(root, tmp_path):
    table = frozen_features(cnn(), GNMDataset(val_fraction=0, root=str(root), context=2), "train")
    script = f"""
import numpy as np, torch
from n2n.data.cache import frozen_features
from n2n.data.dataset import GNMDataset
from n2n.models.encoders import TinyCNN
torch.manual_seed(0)
enc = TinyCNN(channels=(4, 8), out_dim=8, frozen=True)
def boom(*a, **k):
    raise SystemExit("recomputed")
enc.forward = boom
t = frozen_features(enc, GNMDataset(val_fraction=0, root={str(root)!r}, context=2), "train")
print(t.key, float(t[np.arange(len(t))].sum()))
"""
    env = {**os.environ, "N2N_CACHE": str(tmp_path / "cache"), "HF_HUB_OFFLINE": "1"}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=REPO,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    key, total = out.stdout.split()
    assert key == table.key and abs(float(total) - float(table[np.arange(len(table))].sum())) < 1e-3


def _key(encoder: nn.Module, plugin: GNMDataset, split: str = "train") -> str:
    return frozen_features(encoder, plugin, split, "vision").key


def test_invalidated_by_dataset_content(root):
    before = _key(cnn(), GNMDataset(val_fraction=0, root=str(root), context=2))
    rng = np.random.default_rng(5)
    (root / "b" / "traj_data.pkl").write_bytes(pickle.dumps({"position": rng.normal(size=(9, 2)), "yaw": np.zeros(9)}))
    assert _key(cnn(), GNMDataset(val_fraction=0, root=str(root), context=2)) != before
    from PIL import Image

    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    after_pkl = _key(cnn(), plugin)
    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(root / "a" / "4.jpg")
    assert _key(cnn(), GNMDataset(val_fraction=0, root=str(root), context=2)) not in (before, after_pkl)


def test_text_features_follow_narrations_only(root):
    text = HashedBagOfWords(buckets=64, out_dim=6, frozen=True)
    t0 = frozen_features(text, GNMDataset(val_fraction=0, root=str(root), context=2), "train").key
    v0 = _key(cnn(), GNMDataset(val_fraction=0, root=str(root), context=2))
    (root / "narrations.jsonl").write_text(json.dumps({"traj": "a", "frame": 2, "text": "nobody"}) + "\n")
    assert frozen_features(text, GNMDataset(val_fraction=0, root=str(root), context=2), "train").key != t0
    assert _key(cnn(), GNMDataset(val_fraction=0, root=str(root), context=2)) == v0  # vision features don't depend on narrations


def test_invalidated_by_encoder_params(root):
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    assert _key(cnn(out_dim=8), plugin) != _key(cnn(out_dim=16), plugin)
    torch.manual_seed(0)
    wider = TinyCNN(channels=(4, 16), out_dim=8, frozen=True)
    assert _key(wider, plugin) != _key(cnn(out_dim=8), plugin)


def test_invalidated_by_weights_digest(root):
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    a, b = FakeVision("file:aaaa"), FakeVision("file:bbbb")
    b.load_state_dict(a.state_dict())  # same tensors: only the declared digest differs
    assert _key(a, plugin) != _key(b, plugin)
    assert _key(FakeVision("file:aaaa"), plugin) == _key(a, plugin)  # digest given: tensors not hashed
    # random init has no real digest: the parameters themselves are hashed
    assert _key(cnn(seed=0), plugin) == _key(cnn(seed=0), plugin)
    assert _key(cnn(seed=0), plugin) != _key(cnn(seed=1), plugin)


def test_weights_file_digest(root, tmp_path):
    from n2n.models.weights import resolve_weights

    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    enc = cnn()
    f1, f2 = tmp_path / "w1.pt", tmp_path / "w2.pt"
    torch.save(enc.state_dict(), f1)
    torch.save(cnn(seed=3).state_dict(), f2)
    enc.weights = resolve_weights(str(f1))
    k1 = _key(enc, plugin)
    enc.weights = resolve_weights(str(f2))
    assert _key(enc, plugin) != k1


def test_invalidated_by_image_size(root):
    enc = cnn()
    small = frozen_features(enc, GNMDataset(val_fraction=0, root=str(root), context=2, image_size=[8, 8]), "train")
    full = frozen_features(enc, GNMDataset(val_fraction=0, root=str(root), context=2), "train")
    assert small.key != full.key and small.meta["identity"]["image_size"] == [8, 8]


def test_split_is_part_of_the_key(root):
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    train, test = frozen_features(cnn(), plugin, "train"), frozen_features(cnn(), plugin, "test")
    assert train.key != test.key and len(test) == 9 and test.split == "test"


def test_refuses_trainable_encoders(root):
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="not frozen"):
        frozen_features(TinyCNN(channels=(4, 8), out_dim=8, frozen=False), plugin, "train")
    enc = cnn()
    enc.head.weight.requires_grad_(True)  # claims frozen, but a parameter still trains
    with pytest.raises(ValueError, match="not frozen"):
        frozen_features(enc, plugin, "train")


def test_datamodule_attaches_features(root):
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    vis, txt = cnn(), HashedBagOfWords(buckets=64, out_dim=6, frozen=True)
    train_vis = frozen_features(vis, plugin, "train")
    dm = N2NDataModule(plugin, batch_size=4, load_frames="past",
                       features={"vision": feature_provider(vis, plugin), "text": feature_provider(txt, plugin)})
    batch = next(iter(dm.train_dataloader()))
    assert batch["future_feats"].shape == (4, 2, 8) and batch["text_feats"].shape == (4, 6)
    assert "future_frames" not in batch and "past_frames" in batch
    torch.testing.assert_close(batch["future_feats"][0], train_vis[batch["future_frame_ids"][0]])
    val = next(iter(dm.loader("test")))  # another split gets its own tables
    assert val["future_feats"].shape[1:] == (2, 8) and set(val["traj"]) == {"c"}
    # a fixed table is checked against the split it is used on
    dm_bad = N2NDataModule(plugin, batch_size=4, features={"vision": train_vis})
    assert dm_bad.split_dataset("train")[0]["future_feats"].shape == (2, 8)
    with pytest.raises(ValueError, match="rows but split 'test'"):
        dm_bad.split_dataset("test")


def test_a_damaged_table_is_rebuilt_with_a_line_saying_why(root, tmp_path, caplog):
    """The sidecar keeps the table's size and SHA-256: the same-size corruption a shape check
    cannot see is caught on reuse."""
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    enc = cnn()
    first = frozen_features(enc, plugin, "train", dtype="float32")
    want = first[np.arange(18)].clone()
    meta = json.loads((tmp_path / "cache" / "features" / f"{first.key}.json").read_text())
    assert meta["file"]["size"] == first.path.stat().st_size and len(meta["file"]["sha256"]) == 64
    raw = bytearray(first.path.read_bytes())
    raw[-4:] = b"\x00\x00\xc0\x7f"    # a NaN in the last row, the file's size unchanged
    first.path.write_bytes(bytes(raw))
    counter = Counting(enc)
    with caplog.at_level("WARNING", logger="n2n.data"):
        again = frozen_features(enc, plugin, "train", dtype="float32")
    assert counter.calls > 0 and "checksum differs" in caplog.text
    torch.testing.assert_close(again[np.arange(18)], want)
    caplog.clear()
    counter.calls = 0
    frozen_features(enc, plugin, "train", dtype="float32")   # intact now: reused, nothing said
    assert counter.calls == 0 and "rebuilding" not in caplog.text


def test_other_ranks_read_rank_zeros_table_and_never_compute(root, monkeypatch):
    plugin = GNMDataset(val_fraction=0, root=str(root), context=2)
    enc = cnn()
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("N2N_RANK0_WAIT_S", "0.3")
    counter = Counting(enc)
    with pytest.raises(TimeoutError, match="rank 0"):   # nothing written yet: rank 1 waits, computes nothing
        frozen_features(enc, plugin, "train")
    assert counter.calls == 0
    monkeypatch.setenv("RANK", "0")
    built = frozen_features(enc, plugin, "train")
    monkeypatch.setenv("RANK", "1")
    counter.calls = 0
    read = frozen_features(enc, plugin, "train")
    assert counter.calls == 0 and read.key == built.key and len(read) == 18
