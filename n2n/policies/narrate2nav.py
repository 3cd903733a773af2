"""Narrate2Nav: Teacher (future frames, waypoints, narration) -> Student pretraining (Barlow Twins
on the ctx token) -> Student fine-tuning (waypoint loss). The Student is the deployable network."""
from __future__ import annotations

from typing import Any

from torch import nn

from n2n.config.schema import BOOL, LIST, POSITIVE_INT, PROBABILITY, Slot
from n2n.config.stages import Option, StageConfig
from n2n.errors import UserError
from n2n.models.navnet import NavigationNet
from n2n.policies.base import (BenchCase, BenchNet, DerivedTable, Policy, StageSpec, Upstream, dagger_sections,
                              dagger_stage, register_policy)

TEACHER_CTX = "teacher_ctx"  # the derived table's name: teacher_ctx_<split>.npy in the Teacher's folder
TEACHER_MODEL = ("d_model", "vision", "text", "fusion", "positional", "transformer", "decoder")
STUDENT_MODEL = ("d_model", "student_vision", "student_fusion", "positional", "transformer", "decoder",
                 "goal_mask_prob")


# The paper's optimiser (AdamW at every stage's default lr, n2n.config.stages) for every stage;
# 267 Teacher epochs, 747 Student ones.
PAPER_STAGE = StageConfig(batch_size=64, weight_decay=0.01, scheduler="cosine")
TEACHER = PAPER_STAGE.replace({"feature_cache": Option(BOOL, True), "waypoint_dropout": Option(PROBABILITY, 0.0)},
                              epochs=267)
PRETRAIN = PAPER_STAGE.replace({"loss": Option(Slot("loss"), {"name": "barlow_twins"})}, epochs=300)
FINETUNE = PAPER_STAGE.replace({"freeze_encoder": Option(BOOL, False)}, epochs=447)


#: the paper's input size and the Student's published encoder weights, over the defaults (the
#: paper's architecture): the size `n2n bench` times (experiments/paper/narrate2nav.yaml trains it)
PAPER_STUDENT = {"data": {"image_size": [224, 224]},
                 "model": {"student_vision": {"name": "resnet50", "image_size": 224, "pretrained": "a1_in1k"}}}


FINETUNE_STAGE = StageSpec("finetune", holds="student", uses=("pretrain",), hashed=("loss",), model_keys=STUDENT_MODEL)


@register_policy
class Narrate2Nav(Policy):
    """The paper's policy. Fusion variants (``model.fusion``) change the Teacher only; the Student
    keeps ``model.student_fusion`` (early fusion of its observation tokens) unless set."""

    name = "narrate2nav"
    #: experiments/quickstart.yaml's sizes (`size: tiny`): tiny encoders, a 2-layer transformer
    tiny = {"model": {"d_model": 64,
                      "vision": {"name": "tiny_cnn", "channels": [16, 32, 32, 64], "out_dim": 64, "frozen": True},
                      "text": {"name": "tiny_text", "out_dim": 64},
                      "student_vision": {"name": "tiny_cnn", "channels": [16, 32, 32, 64], "out_dim": 64},
                      "transformer": {"layers": 2, "heads": 4, "ff_mult": 2, "dropout": 0.1},
                      "decoder": {"name": "mlp", "hidden": [128]}, "projector": [256, 256, 256]}}
    bench_default = True
    experiments = {"quickstart": "quickstart.yaml", "paper": "paper/narrate2nav.yaml"}

    stages = (
        StageSpec("teacher", holds="teacher", hashed=("loss",), model_keys=TEACHER_MODEL, deployable=False),
        # revision 1: validates on one Barlow Twins loss over the whole split (it stops on that)
        StageSpec("pretrain", holds="student", needs=("teacher",), model_keys=(*STUDENT_MODEL, "projector"),
                  revision=1),
        FINETUNE_STAGE,
        # the Student alone learns from the new states: see docs/dagger.md ("the Teacher")
        dagger_stage(FINETUNE_STAGE),
    )

    def schema(self) -> dict[str, Any]:
        return {
            "model": {
                "d_model": POSITIVE_INT,
                "vision": Slot("encoder", modality="vision"),
                "text": Slot("encoder", nullable=True, modality="text"),
                "student_vision": Slot("encoder", modality="vision"),
                "fusion": Slot("fusion", injected=("d_model", "has_actions")),
                "student_fusion": Slot("fusion", injected=("d_model", "has_actions")),
                "positional": Slot("positional", injected=("d_model",)),
                "transformer": {"layers": POSITIVE_INT, "heads": POSITIVE_INT, "ff_mult": POSITIVE_INT,
                                "dropout": PROBABILITY},
                "decoder": Slot("decoder", injected=("d_model", "horizon")),
                "goal_mask_prob": PROBABILITY,
                "projector": LIST,
            },
            "loss": Slot("loss"),
            "teacher": TEACHER.schema(),
            "pretrain": PRETRAIN.schema(),
            "finetune": FINETUNE.schema(),
            **dagger_sections()[0],
        }

    def defaults(self) -> dict[str, Any]:
        return {
            "model": {
                "d_model": 256,
                "vision": {"name": "dinov2"},          # the Teacher's encoder of future frames (frozen)
                "text": {"name": "clip"},              # the Teacher's narration encoder; null: the text ablation
                "student_vision": {"name": "resnet50"},
                "fusion": {"name": "early"},           # the Teacher's fusion (the ablated one)
                "student_fusion": {"name": "early"},   # the Student's observation path, fixed across fusion ablations
                "positional": {"name": "learned"},
                "transformer": {"layers": 6, "heads": 8, "ff_mult": 4, "dropout": 0.1},
                "decoder": {"name": "mlp"},
                "goal_mask_prob": 0.5,
                "projector": [1024, 1024, 1024],       # Barlow Twins projector widths (Linear-BN-ReLU x2, Linear)
            },
            "loss": {"name": "mse"},                   # the waypoint loss of the teacher and finetune stages
            "teacher": TEACHER.defaults(),
            "pretrain": PRETRAIN.defaults(),
            "finetune": FINETUNE.defaults(),
            **dagger_sections()[1],
        }

    def check(self, cfg: dict[str, Any], source: str) -> None:
        projector = cfg["model"]["projector"]
        if not projector or not all(isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in projector):
            raise UserError(f"{source}: model.projector: expected a non-empty list of positive ints (layer widths), "
                            f"got {projector!r}")
        if "pretrain" in cfg["stages"] and cfg["pretrain"]["batch_size"] < 2:
            raise UserError(f"{source}: pretrain.batch_size: Barlow Twins needs at least 2 samples a batch, "
                            f"got {cfg['pretrain']['batch_size']}")

    # ------------------------------------------------------------------ networks
    def build_net(self, cfg: dict[str, Any]) -> NavigationNet:
        from n2n.models.build import build_student

        return build_student(cfg)

    def build_teacher(self, cfg: dict[str, Any]) -> nn.Module:
        from n2n.models.build import build_teacher

        return build_teacher(cfg, waypoint_dropout=cfg["teacher"]["waypoint_dropout"])

    def networks(self, cfg: dict[str, Any], stages: tuple[str, ...]) -> dict[str, nn.Module]:
        out: dict[str, nn.Module] = {}
        if "teacher" in stages:  # a from-scratch Student builds no Teacher
            out["teacher"] = self.build_teacher(cfg)
        out["student"] = self.build_net(cfg)
        return out

    def bench_cases(self) -> tuple[BenchCase, ...]:
        return (BenchCase(self.name, "paper-size Student (ResNet50, 6x256x8 transformer)", self.paper_student),)

    def paper_student(self, image_size: tuple[int, int] | None = None) -> BenchNet:
        """The paper-size Student in eval mode with random init (timing and counting do not
        depend on weight values; the published weights would need a hub), and its config."""
        from n2n.models.weights import without_pretrained

        size = [] if image_size is None else [f"data.image_size=[{image_size[0]}, {image_size[1]}]",
                                              f"model.student_vision.image_size=[{image_size[0]}, {image_size[1]}]"]
        cfg, unloaded = without_pretrained(self.config(PAPER_STUDENT, overrides=size))
        return BenchNet(self.build_net(cfg).eval(), cfg, tuple(unloaded))

    # ------------------------------------------------------------------ training
    def module(self, stage: str, cfg: dict[str, Any], upstream: Upstream) -> Any:
        """The stage's networks built here (in the order that draws their initial weights) and
        handed to its LightningModule, upstream weights loaded."""
        from n2n.models.build import build_projector, build_slot
        from n2n.training import StudentFinetuneModule, StudentPretrainModule, TeacherModule

        if stage == "teacher":
            return TeacherModule(cfg, self.build_teacher(cfg), build_slot("loss", cfg["loss"], "loss"))
        student = self.build_net(cfg)
        if stage == "pretrain":
            teacher = self.build_teacher(cfg)
            teacher.load_state_dict(upstream["teacher"].state_dict)
            d, dims = cfg["model"]["d_model"], list(cfg["model"]["projector"])
            return StudentPretrainModule(cfg, student, teacher, build_projector(d, dims), build_projector(d, dims),
                                         build_slot("loss", cfg["pretrain"]["loss"], "pretrain.loss"))
        pre = upstream.get("pretrain")
        if pre is not None:
            student.load_state_dict(pre.state_dict)
        return StudentFinetuneModule(cfg, student, build_slot("loss", cfg["loss"], "loss"))

    def datamodule(self, stage: str, cfg: dict[str, Any], module: Any, dataset: Any, upstream: Upstream) -> Any:
        from n2n.data.datamodule import N2NDataModule
        from n2n.data.tables import TableDataModule

        stage_cfg = cfg[stage]
        common = {"batch_size": stage_cfg["batch_size"], "seed": cfg["seed"], "eval_batch_size": cfg["eval"]["batch_size"],
                  "drop_last": stage == "pretrain"}  # Barlow Twins needs >1 sample per batch
        if stage == "teacher":
            features, load_frames = teacher_feature_sources(module.teacher, dataset, stage_cfg["feature_cache"])
            return N2NDataModule(dataset, features=features, load_frames=load_frames, **common)
        if stage == "pretrain":  # the frozen Teacher's ctx, a table per split computed once per Teacher
            ctx = DerivedTable(TEACHER_CTX, "teacher", lambda split: teacher_ctx_rows(module.teacher, cfg, dataset, split))
            return TableDataModule(dataset, TEACHER_CTX, upstream.table(ctx), load_frames="past", **common)
        return N2NDataModule(dataset, load_frames="past", **common)

    def frozen_encoders(self, module: Any) -> dict[str, nn.Module]:
        out: dict[str, nn.Module] = {}
        teacher = getattr(module, "teacher", None)
        if teacher is not None:
            out["model.vision"] = teacher.vision
            if teacher.text is not None:
                out["model.text"] = teacher.text
        student = getattr(module, "student", None)
        if student is not None:
            out["model.student_vision"] = student.vision
        return {k: m for k, m in out.items() if getattr(m, "frozen", False)}


def teacher_feature_sources(teacher: nn.Module, dataset: Any, enabled: bool) -> tuple[dict[str, Any], str]:
    """Frozen-feature tables for the Teacher's encoders, and which frames still need decoding."""
    from n2n.data.cache import feature_provider

    features: dict[str, Any] = {}
    if enabled and teacher.vision.frozen:
        features["vision"] = feature_provider(teacher.vision, dataset, "vision")
    if enabled and teacher.text is not None and teacher.text.frozen:
        features["text"] = feature_provider(teacher.text, dataset, "text")
    return features, ("none" if "vision" in features else "future")


def teacher_ctx_rows(teacher: nn.Module, cfg: dict[str, Any], dataset: Any, split: str) -> Any:
    """The frozen Teacher's ctx for every sample of a split. It runs on the device the stage
    trains on (a GPU unless ``trainer.accelerator`` says cpu): the module is still on the CPU
    here, before Lightning moves it, and the Teacher goes back there after."""
    import torch

    from n2n.data.datamodule import N2NDataModule
    from n2n.data.tables import compute_table
    from n2n.device import device_for_accelerator

    teacher.eval()
    features, load_frames = teacher_feature_sources(teacher, dataset, cfg["teacher"]["feature_cache"])
    dm = N2NDataModule(dataset, batch_size=cfg["eval"]["batch_size"], features=features, load_frames=load_frames,
                       num_workers=0)
    device = torch.device(device_for_accelerator(cfg["trainer"].get("accelerator")))
    home = next(teacher.parameters()).device

    def encode(batch: dict[str, Any]) -> Any:
        teacher.to(device)
        return teacher.encode({k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}).ctx

    try:
        return compute_table(encode, dm, split)
    finally:
        teacher.to(home)
