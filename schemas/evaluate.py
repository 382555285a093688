"""Artifacts of stage `evaluate`: predictions and metrics."""

from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, Field

from schemas.common import ObjectId, Rotation9


class PredictionRow(BaseModel):
    """artifacts/evaluate/predictions.parquet: top-k hypotheses per test image, rank 0 = best."""

    SCHEMA_VERSION: ClassVar[int] = 1
    image_id: ObjectId
    protocol: str = Field(description="'zero_annotation', 'few_shot_7', 'upper_bound', ...")
    rank: int = Field(ge=0)
    rotation: Rotation9 = Field(description="predicted object→camera rotation after alignment (R_align)")
    azimuth_deg: float
    elevation_deg: float
    theta_deg: float
    score: float
    error_deg: float | None = Field(default=None, description="geodesic error vs ground truth, degrees")
    aligner: bool = Field(default=False, description="this image's annotation aligned the frames; not scored")


class ProtocolMetrics(BaseModel):
    """One protocol's result on one category. Angles in degrees."""

    protocol: str = Field(description="'zero_annotation', 'upper_bound', 'few_shot_7', ...")
    category: str
    count: int = Field(description="images scored (the aligner image excluded)")
    acc30: float = Field(description="fraction with error < 30°")
    acc10: float = Field(description="fraction with error < 10°")
    median_deg: float
    acc30_top3: float = Field(description="acc30 of the best of the top-3 hypotheses")
    aligner_image: str | None = Field(default=None, description="zero-annotation: the one annotated image")
    acc30_over_aligners: list[float] | None = Field(
        default=None, description="[mean, min, max] acc30 over every choice of the aligner image (each aligns the "
                                  "others by one rotation); the mean is the headline figure")
    acc30_mean_over_aligners: float | None = Field(
        default=None, description="the headline: acc30 averaged over every choice of the aligner image (the first "
                                  "of acc30_over_aligners, as a number for `dvc metrics show`)")
    acc30_seed_aligned: float | None = Field(
        default=None, description="acc30 under the seed-drawn aligner image (the paper's protocol); equals acc30 "
                                  "for zero_annotation, and puts the upper bound on the same footing")
    acc30_oracle_alignment: float | None = Field(
        default=None, description="diagnostic: acc30 with the least-squares alignment over all images")


class Metrics(BaseModel):
    """artifacts/metrics.json: one entry per protocol, so that ``dvc metrics show`` lists their accuracies
    (``zero_annotation.acc30`` …). Timings live in artifacts/evaluate/run_info.json: this file is reproducible."""

    SCHEMA_VERSION: ClassVar[int] = 2
    zero_annotation: ProtocolMetrics | None = None
    upper_bound: ProtocolMetrics | None = None
    mode: str = Field(description="'fast' or 'reference'")
    crop: str = Field(default="known", description="'known' or 'segment': how the test photos were cropped")
    alignment: str = Field(default="rotation", description="'rotation' or 'yaw': what one annotated image fixed "
                                                           "of the learned frame (meshpose.metrics.alignment_from_one)")
    ratio_to_upper_bound: float | None = Field(default=None, description="zero-annotation / upper-bound acc30, both "
                                                                         "averaged over every aligner image")

    @property
    def results(self) -> list[ProtocolMetrics]:
        """The protocols measured, zero-annotation first."""
        return [m for m in (self.zero_annotation, self.upper_bound) if m is not None]

    @classmethod
    def of(cls, results: list[ProtocolMetrics], **fields) -> Metrics:
        return cls(**{r.protocol: r for r in results}, **fields)
