"""The typed config of ``slamsteer train`` (one per model kind in ``training/*.yaml``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from slamsteer.config import StageConfig
from slamsteer.learn.model import DEFAULT_SAP_HIDDEN

ModelKind = Literal["vo_multi", "vo_single", "vo_k", "gt_labels", "oracle"]
#: Columns of ``labels.parquet`` a model may learn; ``gt_*`` are ground truth.
TARGETS = ("dy", "gt_dy", "gt_steering_rad", "steering_rad")
#: The target each kind learns unless the config says otherwise.
DEFAULT_TARGET = {
    "vo_multi": "dy",
    "vo_single": "dy",
    "vo_k": "dy",
    "gt_labels": "gt_dy",
    "oracle": "gt_steering_rad",
}


class TrainConfig(StageConfig):
    """Settings of one training run (saved as ``OUT/config.yaml`` with the values used)."""

    model: ModelKind = Field(
        "vo_multi",
        description="vo_multi: every run; vo_single: the reference run only; vo_k: k runs, the "
        "reference among them; gt_labels: every run, target gt_dy; oracle: true steering",
    )
    data: str | None = Field(None, description="labels dataset folder (holds labels.parquet)")
    target: Literal["dy", "gt_dy", "gt_steering_rad", "steering_rad"] | None = Field(
        None, description="labels.parquet column learned; null = the kind's default"
    )
    ground_truth: bool = Field(
        False,
        description="must be true to learn a gt_* column (only gt_labels and the oracle do); "
        "a labels-gt dataset's steering_rad is ground truth too",
    )
    weathers: list[str] | None = Field(None, description="keep rows of these weathers; null = all")
    k: int | None = Field(None, ge=1, description="vo_k: number of runs (the reference included)")
    seed: int = Field(0, ge=0, description="initial weights, shuffling and the vo_k pick")
    epochs: int = Field(30, ge=1)
    batch_size: int = Field(64, ge=1)
    lr: float = Field(1e-4, gt=0.0, description="Adam learning rate (the paper's 1e-4)")
    sap_hidden: int = Field(DEFAULT_SAP_HIDDEN, ge=1, description="width of the SAP's hidden FC")
    block_m: float = Field(
        10.0, gt=0.0, description="route-distance block (m) of the train/validation split"
    )
    val_every: int = Field(
        10, ge=2, description="every val_every-th block (from val_offset) goes to validation"
    )
    val_offset: int = Field(5, ge=0, description="index (mod val_every) of the validation blocks")
    gap_m: float = Field(
        1.0, ge=0.0, description="training frames this close (m) to a validation block are dropped"
    )
    alpha: float | None = Field(
        None, gt=0.0, description="delta = atan(alpha*dy) (1/m); null = the dataset's"
    )
    threads: int | None = Field(None, ge=1, description="torch threads; null = all cores")
    progress: bool = Field(True, description="progress bar (only on a terminal)")

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        target = self.target_column
        if self.model == "vo_k" and self.k is None:
            raise ValueError("model vo_k needs k (the number of runs)")
        if self.model != "vo_k" and self.k is not None:
            raise ValueError(f"k is only for model vo_k, not {self.model}")
        allowed = {"gt_labels": ("gt_dy",), "oracle": ("gt_steering_rad",)}
        allowed = allowed.get(self.model, ("dy", "steering_rad"))
        if target not in allowed:
            raise ValueError(f"model {self.model} learns {' or '.join(allowed)}, not {target}")
        if target.startswith("gt_") != self.ground_truth:
            raise ValueError(
                f"target {target}: ground_truth must be {target.startswith('gt_')} "
                "(only gt_labels and the oracle read ground-truth columns)"
            )
        if self.val_offset >= self.val_every:
            raise ValueError("val_offset must be below val_every")
        return self

    @property
    def target_column(self) -> str:
        return self.target or DEFAULT_TARGET[self.model]

    @property
    def target_is_steering(self) -> bool:
        return self.target_column.endswith("steering_rad")
