"""Run sizes of the bench suites (``--budget``), and ``--set`` overrides applied to every variant."""

from __future__ import annotations

from dataclasses import dataclass, replace

from stages.base import ConfigError

__all__ = ["Budget", "BUDGETS", "get_budget", "with_sets"]


@dataclass(frozen=True)
class Budget:
    """Run sizes of one ``--budget``. ``sets`` are ``section.key=value`` overrides over ``preset`` applied to every
    variant; the counts below are set per variant on top of them."""

    name: str
    preset: str
    sets: tuple[str, ...]
    num_train: int  # unannotated training instances (accuracy, levers; ablation except Table 4)
    num_test: int  # test images per data setting
    num_views: int  # views per instance (accuracy, levers; ablation except Table 3)
    few_shot_k: tuple[int, ...]
    view_counts: tuple[int, ...]  # Table 3
    instance_counts: tuple[int, ...]  # Table 4
    sigma_azimuth_deg: tuple[float, ...]
    janus_p: tuple[float, ...]
    speed_instances: int  # training instances of the speed suite's model
    speed_images: int  # test images timed per mode
    speed_repeats: int  # timed runs of the fast mode per image (the reference runs once per image)
    speed_reference_steps: int = 300  # Adam steps of the NeMo-style reference (NeMo: 300)
    # few-shot and supervised models see as many training images (epochs × views) as the zero-annotation model,
    # whatever k (False: the same epochs, so more annotated sets mean more steps)
    equal_steps: bool = True
    seeds: tuple[int, ...] = (0,)  # base.seed of each repetition (the levers suite reports mean ± std over them)
    description: str = ""
    num_validation: int | None = None  # validation images per data setting (levers); None = 3 × num_test

    @property
    def validation_images(self) -> int:
        """Validation images per data setting: ``num_validation``, or three times the test split (as prepare's
        default, 120 beside 40)."""
        return self.num_validation if self.num_validation is not None else 3 * self.num_test


_COMMON = ("evaluate.overlays=0",)
_CPU_MODEL = ("train.encoder=resnet_tiny", "superres.scale=1")
# 64-px views, d = 64, 162 vertices: about 6× cheaper per training image than the README's 128 px / d 128 / 642
_CPU_64PX = ("prepare.image_size=128", "generate.image_size=64", "train.image_size=64", "train.d=64",
             "train.icosphere_subdivisions=2", "merge.finetune_epochs=1", "merge.num_rotations=4000")

BUDGETS: dict[str, Budget] = {b.name: b for b in [
    Budget("run", "default", _COMMON, num_train=24, num_test=40, num_views=42, few_shot_k=(7, 20, 50),
           view_counts=(1, 5, 10, 20, 42, 84), instance_counts=(1, 5, 12, 24, 40),
           sigma_azimuth_deg=(0.0, 5.0, 10.0, 20.0), janus_p=(0.0, 0.05, 0.2), speed_instances=12, speed_images=20,
           speed_repeats=3, seeds=(0, 1, 2),
           description="the default `pipeline run` itself (preset default, 24 instances × 42 views, 40 test images), "
                       "three seeds: about 6 minutes a run on 2 CPU cores"),
    Budget("smoke", "smoke", _COMMON + ("train.epochs=1", "merge.finetune_epochs=1", "prepare.image_size=96",
                                        "evaluate.refine_steps=3"),
           num_train=2, num_test=4, num_views=8, few_shot_k=(2, 3), view_counts=(1, 8), instance_counts=(1, 2),
           sigma_azimuth_deg=(0.0, 10.0), janus_p=(0.05, 0.2), speed_instances=2, speed_images=2, speed_repeats=2,
           speed_reference_steps=30,
           description="seconds; the tests' size (numbers mean nothing)"),
    Budget("small", "default", _COMMON + _CPU_MODEL + _CPU_64PX + (
        "train.epochs=6", "evaluate.azimuth_step_deg=10.0", "evaluate.elevation_deg=[-30.0, 60.0, 10.0]",
        "evaluate.theta_deg=[-30.0, 30.0, 10.0]", "evaluate.refine_steps=10"),
           num_train=6, num_test=12, num_views=16, few_shot_k=(3, 7, 12), view_counts=(1, 4, 16, 32),
           instance_counts=(1, 3, 6, 12), sigma_azimuth_deg=(0.0, 10.0, 20.0), janus_p=(0.0, 0.05, 0.2),
           speed_instances=3, speed_images=4, speed_repeats=3,
           description="minutes per suite on 2 CPU cores; a quick look"),
    Budget("default", "default", _COMMON + _CPU_MODEL + _CPU_64PX + (
        "train.epochs=8", "evaluate.azimuth_step_deg=7.5", "evaluate.elevation_deg=[-30.0, 60.0, 7.5]",
        "evaluate.theta_deg=[-30.0, 30.0, 7.5]", "evaluate.refine_steps=15"),
           num_train=12, num_test=24, num_views=24, few_shot_k=(7, 20, 50), view_counts=(1, 5, 10, 20, 84),
           instance_counts=(1, 5, 12, 20, 40), sigma_azimuth_deg=(0.0, 5.0, 10.0, 20.0), janus_p=(0.0, 0.05, 0.2),
           speed_instances=4, speed_images=8, speed_repeats=3,
           description="2 CPU cores: accuracy ≤ 30 min, ablation ≤ 60 min, speed ≤ 5 min"),
    Budget("full", "default", _COMMON + (
        "prepare.image_size=256", "generate.image_size=128", "train.image_size=128", "train.epochs=6",
        "merge.finetune_epochs=2"),
           num_train=50, num_test=100, num_views=84, few_shot_k=(7, 20, 50), view_counts=(1, 5, 10, 20, 84),
           instance_counts=(1, 20, 50, 100, 150), sigma_azimuth_deg=(0.0, 5.0, 10.0, 20.0), janus_p=(0.0, 0.05, 0.2),
           speed_instances=12, speed_images=20, speed_repeats=5, equal_steps=False,
           description="the paper's counts at the README model size (128 px, d = 128, 642 vertices, 6 epochs, "
                       "few-shot and supervised at the same epochs); hours on a CPU, meant for a GPU"),
]}


def get_budget(name: str) -> Budget:
    if name not in BUDGETS:
        raise ConfigError(f"--budget {name!r}: choose from {', '.join(BUDGETS)}")
    return BUDGETS[name]


def with_sets(budget: Budget, sets: list[str] | None) -> Budget:
    """The budget with ``sets`` appended to its overrides; unknown keys or bad values fail here, before any run."""
    if not sets:
        return budget
    from pipeline.params import resolve_params

    resolve_params(budget.preset, list(budget.sets) + list(sets))
    return replace(budget, sets=tuple(budget.sets) + tuple(sets))
