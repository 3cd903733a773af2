"""Tiny GNM-format datasets written by the tests themselves (no generator, no download), and a
progress bar that counts."""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
from PIL import Image

from n2n.progress import Bar

SCENARIOS = ("crowd", "frontal_approach", "human_following", "narrow_passageway", "intersection")


def make_gnm(root: Path, n_train: int = 5, n_test: int = 2, T: int = 16, size=(24, 32), seed: int = 0) -> Path:
    """Curving trajectories whose frames encode the turn rate, so a model can learn something. Five
    training trajectories: one is carved into validation, four (20 samples) remain for a batch of 16."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    names = {"train": [], "test": []}
    scenarios, narrations = {}, []
    for i in range(n_train + n_test):
        split = "train" if i < n_train else "test"
        name = f"{SCENARIOS[i % 5]}_{i:04d}"
        names[split].append(name)
        scenarios[name] = SCENARIOS[i % 5]
        turn = rng.uniform(-0.3, 0.3)
        yaw = np.cumsum(np.full(T, turn)) + rng.uniform(-np.pi, np.pi)
        pos = np.cumsum(0.5 * np.stack([np.cos(yaw), np.sin(yaw)], 1), axis=0)
        (root / name).mkdir(exist_ok=True)
        for t in range(T):
            img = np.full((*size, 3), 90, np.uint8)
            col = int((turn + 0.3) / 0.6 * (size[1] - 4))
            img[:, col:col + 4] = (220, 40, 40)
            img[t % size[0], :, 1] = 200
            Image.fromarray(img).save(root / name / f"{t}.jpg", quality=95)
            narrations.append({"traj": name, "frame": t, "text": f"the path bends {'left' if turn > 0 else 'right'}"})
        with open(root / name / "traj_data.pkl", "wb") as fh:
            pickle.dump({"position": pos.astype(np.float64), "yaw": yaw.astype(np.float64)}, fh, protocol=4)
    for split, lst in names.items():
        (root / "data_splits" / split).mkdir(parents=True, exist_ok=True)
        (root / "data_splits" / split / "traj_names.txt").write_text("\n".join(lst) + "\n")
    (root / "scenarios.json").write_text(json.dumps(scenarios))
    (root / "narrations.jsonl").write_text("\n".join(json.dumps(r) for r in narrations) + "\n")
    (root / "dataset.yaml").write_text("fps: 2\nmetric_waypoint_spacing: 0.5\n")
    return root


TINY_OVERRIDES = [
    "model.d_model=32",
    "model.vision.channels=[8,16]", "model.vision.out_dim=16",
    "model.student_vision.channels=[8,16]", "model.student_vision.out_dim=16",
    "model.text.out_dim=16", "model.text.buckets=256",
    "model.transformer.layers=1", "model.transformer.heads=4",
    "model.projector=[32,32]", "model.decoder.hidden=[32]",
    "teacher.epochs=2", "pretrain.epochs=2", "finetune.epochs=2",
    "teacher.batch_size=16", "pretrain.batch_size=16", "finetune.batch_size=16", "eval.batch_size=32",
    "eval.metrics=[ade,fde,aoe]",
]


def tiny_overrides(root: Path) -> list[str]:
    return ["data.name=gnm", f"data.root={root}", "data.image_size=null", *TINY_OVERRIDES]


def tiny_model(text: bool = False, fusion: str = "early", positional: str = "learned") -> dict:
    """The ``model`` section of a tiny, fully resolved config (no validation pass needed)."""
    return {
        "d_model": 32,
        "vision": {"name": "tiny_cnn", "channels": [8, 16], "out_dim": 24, "image_size": None,
                   "pretrained": None, "frozen": True},
        "text": {"name": "tiny_text", "buckets": 128, "out_dim": 20, "pretrained": None, "frozen": False} if text else None,
        "student_vision": {"name": "tiny_cnn", "channels": [8, 16], "out_dim": 24, "image_size": None,
                           "pretrained": None, "frozen": False},
        "fusion": {"name": fusion, **({"hidden_mult": 2} if fusion == "early" else {})},
        "positional": {"name": positional, "max_len": 64},
        "transformer": {"layers": 1, "heads": 4, "ff_mult": 2, "dropout": 0.0},
        "decoder": {"name": "mlp", "hidden": [32], "dropout": 0.0},
        "goal_mask_prob": 0.5,
        "projector": [64, 64],
    }


def fake_run(folder: Path, cfg: dict, state_dict: dict) -> Path:
    """A run folder as the runner writes it, holding one finished finetune artifact."""
    from n2n.artifacts import save_artifact

    save_artifact(folder / "finetune" / "model.pt", stage="finetune", stage_hash="t", config=cfg,
                  state_dict=state_dict)
    (folder / "run.json").write_text(json.dumps({"stages": {"finetune": "finetune"}}))
    return folder


def baseline_overrides(root: Path, name: str, epochs: int = 2, batch_size: int = 16) -> list[str]:
    """A baseline's CPU card on a tiny GNM folder: its own data slot, with the card's
    ``data.action_horizon`` set again (NoMaD's 8 actions), its ``train`` stage short."""
    return ["data.name=gnm", f"data.root={root}", "data.image_size=null", *card_horizon(name),
            f"train.epochs={epochs}", f"train.batch_size={batch_size}", "eval.batch_size=32"]


def card_horizon(name: str) -> list[str]:
    """The override setting a baseline's CPU card's ``data.action_horizon`` again (NoMaD's 8, which
    the policy's own check requires); none where the card leaves it alone."""
    from n2n.config import load_yaml_tree

    actions = (load_yaml_tree(policy_card(name)).get("data") or {}).get("action_horizon")
    return [f"data.action_horizon={actions}"] if actions else []


REPO = Path(__file__).resolve().parents[1]


def baseline_names() -> list[str]:
    """Every registered policy built on BaselinePolicy (one network, one ``train`` stage): the
    tests over the baselines iterate this, never a list of names, so a new one is tested too."""
    from n2n import registry
    from n2n.policies.baselines import BaselinePolicy

    return [n for n in registry.names("policy") if issubclass(registry.get("policy", n), BaselinePolicy)]


def tiny_net(name: str, **overrides):
    """A baseline's network at its CPU size (``Policy.tiny``)."""
    from n2n.policies import get_policy

    policy = get_policy(name)
    return policy.net_class(**{**policy.tiny.get("model", {}), **overrides})


def tiny_loss(name: str, **options):
    """A baseline's training criterion at its published ``train`` options (changed by ``options``)."""
    from n2n.policies import get_policy

    policy = get_policy(name)
    return policy.build_loss({"train": {**policy.train.defaults(), **options}})


def published_counts(name: str) -> tuple[int, int, int]:
    """(total, trainable, published total) of a policy's network at its published defaults; the
    published total adds what the published code holds and ours does not."""
    from n2n.policies import get_policy
    from n2n.policies.published import published_counts as counts

    c = counts(get_policy(name))
    return c.total, c.trainable, c.published_code


def published_row(name: str) -> str:
    """The row docs/baselines.md's table holds for a policy: our counts and the published one."""
    from n2n.policies import get_policy
    from n2n.policies.published import counts_row

    return counts_row(get_policy(name))


def policy_card(name: str) -> Path:
    """A policy's CPU-sized experiment (its ``experiments["quickstart"]``), or (a policy without
    one, e.g. a new plugin) the shared CPU settings with the policy named."""
    from n2n.policies import get_policy

    own = get_policy(name).experiments.get("quickstart")
    card = REPO / "experiments" / own if own else None
    return card if card is not None and card.is_file() else REPO / "experiments" / "cpu.yaml"


def policy_overrides(name: str, root: Path, epochs: int = 2, batch_size: int = 16) -> list[str]:
    """Overrides making ``policy_card(name)`` tiny, on a ``make_gnm`` folder."""
    from n2n.policies import get_policy

    if policy_card(name) == REPO / "experiments" / "cpu.yaml":
        return ["data.name=gnm", f"data.root={root}", "data.image_size=null", f"policy.name={name}"]
    if name in baseline_names():
        return baseline_overrides(root, name, epochs, batch_size)
    sizes = [f"{s.name}.{k}={v}" for s in get_policy(name).stages
             for k, v in (("epochs", epochs), ("batch_size", batch_size))]
    return [*tiny_overrides(root), *sizes]


class Counting(Bar):
    """A bar that records what it is told."""

    def __init__(self):
        super().__init__()
        self.done, self.total, self.texts = 0.0, None, []

    def advance(self, n: float = 1) -> None:
        self.done += n

    def set_total(self, total) -> None:
        self.total = total

    def describe(self, text: str) -> None:
        self.texts.append(text)


#: Python source that runs each argv of the JSON list in ``sys.argv[1]`` through ``n2n.cli.main``
#: in one interpreter (imports once), leaving their exit codes in ``codes``: tests append what
#: they print.
CLI_EACH = """
import json, sys
from n2n.cli import main
codes = []
for argv in json.loads(sys.argv[1]):
    try:
        codes.append(main(argv))
    except SystemExit as exc:
        codes.append(exc.code)
"""


def install_entry_point(site: Path, package: str, source: str | None = None, entry: str | None = None) -> Path:
    """``site/<package>/__init__.py`` (``source``, when given) and the dist-info folder ``pip
    install`` leaves beside it, declaring the package in the ``n2n.plugins`` entry-point group:
    what the registry's discovery finds once ``site`` is on ``sys.path``. Returns the package."""
    pkg = site / package
    pkg.mkdir(parents=True, exist_ok=True)
    if source is not None:
        (pkg / "__init__.py").write_text(source)
    dist_name = package.replace("_", "-")
    dist = site / f"{package}-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist_name}\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[n2n.plugins]\n{entry or package} = {package}\n")
    return pkg
