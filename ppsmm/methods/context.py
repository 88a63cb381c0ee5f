"""The run context every method trains from, with its defaults: the same data, steps, batch size and proxy
architecture for every method (a method folder reads what it needs from here and from `ppsmm.methods.shared`)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from ppsmm.augment import DEFAULT_AUGMENTATION, AugmentConfig
from ppsmm.bases.interface import BasePolicy
from ppsmm.curves import TENSORBOARD_FOLDER, OpenCurves, curve_opener
from ppsmm.data import DemoData
from ppsmm.fusion import DEFAULT_ENCODERS
from ppsmm.models.action_expert import ExpertConfig
from ppsmm.models.flow_policy import ActionNormalizer, PolicyConfig
from ppsmm.training import TrainConfig

# The proxy architecture (paper App. "Network Details": the same for reference and task proxy).
# The RGB encoders start from the shipped suite-pretrained backbones (the role DINOv3 plays for the authors) and keep
# them frozen, their features cached per dataset frame (`ppsmm.feature_cache`): on Phone at 1,000 steps per stage
# frozen, fine-tuned and from-scratch proxies are within one training's spread of each other (task proxy alone
# 41 / 49 / 49%, PPS at gamma 1.0 47 / 58 / 53%; results/proxy-recipe), and the frozen step is about 3x cheaper,
# which is what makes the 20,000-step comparison affordable on two cores. Fine-tune with
# `--set proxy.encoder_kwargs.rgb.freeze_backbone=false`; train from scratch with `...rgb/front.backbone=null`.
PRETRAINED_RGB = {"rgb": {"freeze_backbone": True}, "rgb/front": {"backbone": "suite/front"},
                  "rgb/wrist": {"backbone": "suite/wrist"}}

# The point cloud: one token per marble the shipped height-map backbone detects (`pointcloud-peaks` on `suite-bev`,
# pretrained on suite layouts, no Marble scene), frozen and cached like the RGB backbones. On Marble's validation
# layouts at 5,000 steps the task proxy places both marbles in 36% of episodes with it and 10% with the DP3-style
# PointNet it replaces (paired, p = 3e-6; results/cloud-backbone). `--set proxy.encoders.pointcloud=pointcloud`
# brings the PointNet back.
PRETRAINED_CLOUD = {"pointcloud/front": {"backbone": "suite-bev/front", "freeze_backbone": True}}
PROXY_ENCODERS = {**DEFAULT_ENCODERS, "pointcloud": "pointcloud-peaks"}

# Default proxy: ~1/5 of our 4M-parameter base, as the authors' proxies are a small fraction of pi0.5.
DEFAULT_PROXY = PolicyConfig(encoders=dict(PROXY_ENCODERS), token_dim=128, expert=ExpertConfig(width=128, depth=3),
                             encoder_kwargs={**PRETRAINED_RGB, **PRETRAINED_CLOUD})



@dataclass
class RunContext:
    """Everything a method's training needs. Every method gets the same data, steps and batch size."""

    task: str
    data: DemoData
    base: BasePolicy
    run_dir: Path
    train: TrainConfig = TrainConfig()
    proxy: PolicyConfig = DEFAULT_PROXY
    augment: AugmentConfig = DEFAULT_AUGMENTATION
    """student augmentation of the proxy-architecture methods' observations (never the base's)."""
    stage_seconds: dict[str, float] = field(default_factory=dict)
    device: torch.device = torch.device("cpu")
    """where the trainable networks are trained (`--device`; under torchrun the rank's device). Not part of the
    run's key: the same run trained on another device is the same run (`ppsmm.methods.run_record.train_key`)."""
    log: str = "none"
    """where the stages' training curves go besides each stage's `losses.jsonl` (`--log`, `ppsmm.curves`: none, or
    tensorboard into `run_dir/tensorboard/<stage>/`). Not part of the run's key: logging changes no weight."""

    @property
    def normalizer(self) -> ActionNormalizer:
        """The base's action normaliser: every method trains and acts in the base's normalised action space, and
        saves this normaliser with what it trains."""
        return self.base.normalizer

    def curves(self, stage: str) -> OpenCurves | None:
        """The opener of stage `stage`'s curves (`ppsmm.training.train`'s `curves`); None with `log` none."""
        return curve_opener(self.log, self.run_dir / TENSORBOARD_FOLDER / stage)

    def proxy_specs(self) -> dict:
        """The task's sensors the proxy reads: everything the dataset has (RGB, state and the extra sensor)."""
        return dict(self.data.sensor_specs)
