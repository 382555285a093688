"""The exported estimator (`pipeline export estimator`): its folder, a torch-free run in a subprocess, the same
poses as the torch model, the fast search alone, and clear errors for a broken folder."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from meshpose.geometry.pose import geodesic_distance
from meshpose.inference.exported import export_estimator, load_exported_model
from meshpose.inference.predictor import PoseEstimator, SearchSettings
from schemas.estimator import ENCODER_ONNX, ESTIMATOR_MANIFEST, POSE_GRID_FILE, EstimatorManifest
from schemas.merge import read_category_hull, read_photo_poses
from schemas.model import HULL_FILE, MESH_FILE, PHOTO_POSES_FILE
from schemas.parquet import ArtifactError

# On the smoke model the exported and the torch estimator differ only by the encoder's float rounding under
# onnxruntime; the search is the same code. Measured: top-1 agreement within 0.001° on all 40 test photos of
# the default run's model, scores within 2e-7. The bounds leave room for another onnxruntime build.
TOP1_AGREEMENT_DEG = 0.5
SCORE_TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def exported(smoke_model_workspace, tmp_path_factory) -> Path:
    target = tmp_path_factory.mktemp("exported")
    export_estimator(smoke_model_workspace / "artifacts" / "merge", target)
    return target


@pytest.fixture(scope="module")
def photos(smoke_model_workspace) -> list[str]:
    return sorted(str(p) for p in (smoke_model_workspace / "artifacts" / "prepare" / "images").glob("test_*.png"))


def test_the_folder_holds_the_four_files_and_a_valid_manifest(exported, smoke_model_workspace):
    for name in (ENCODER_ONNX, MESH_FILE, POSE_GRID_FILE, ESTIMATOR_MANIFEST):
        assert (exported / name).is_file(), name
    # and the merge's hulls for the silhouette term, as they were
    source = read_category_hull(smoke_model_workspace / "artifacts" / "merge" / HULL_FILE)
    hulls = load_exported_model(exported).hulls
    assert hulls is not None and len(hulls) == len(source)
    for a, b in zip(hulls, source, strict=True):
        np.testing.assert_array_equal(a, b)
    # and the training photos' poses for the elevation prior
    photos = read_photo_poses(smoke_model_workspace / "artifacts" / "merge" / PHOTO_POSES_FILE)
    np.testing.assert_array_equal(load_exported_model(exported).photo_rotations, photos)
    # and the foreground head for masks of photos segment rejects
    head, source_head = load_exported_model(exported).foreground_head, PoseEstimator.load(
        smoke_model_workspace / "artifacts" / "merge").model.foreground_head
    assert head is not None and source_head is not None
    np.testing.assert_array_equal(head.weight, source_head.weight)
    assert head.bias == source_head.bias
    manifest = EstimatorManifest.model_validate_json((exported / ESTIMATOR_MANIFEST).read_text())
    model = load_exported_model(exported)
    assert manifest.category == "car" and manifest.settings == model.settings
    assert manifest.tables.h == manifest.tables.w == model.settings.image_size // model.settings.stride
    assert SearchSettings.model_validate(manifest.search) == SearchSettings()


_RUN_EXPORTED = """
import json, sys
from meshpose.inference.predictor import PoseEstimator
est = PoseEstimator.load(sys.argv[1])
out = [[[h.rotation.tolist(), h.score] for h in est.predict(p, top_k=3)] for p in sys.argv[2:-1]]
loaded = sorted({m.split(".")[0] for m in sys.modules} & set(sys.argv[-1].split(",")))
print(json.dumps({"torch_imported": "torch" in sys.modules, "training_packages": loaded, "hypotheses": out}))
"""
# what a training machine has and a deployment must not need (README "Deploying a trained estimator")
_TRAINING_ONLY = "torch,pyarrow,trimesh,dvc,matplotlib,typer,rich,yaml,onnx,onnxscript"


def test_it_runs_without_torch_and_gives_the_torch_models_poses(exported, smoke_model_workspace, photos):
    """In a fresh interpreter the exported folder predicts with torch (or any other training-only package) never
    imported; its top-1 poses and scores match the torch model's on every test photo."""
    run = subprocess.run([sys.executable, "-c", _RUN_EXPORTED, str(exported), *photos, _TRAINING_ONLY],
                         capture_output=True, text=True, check=True)
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["torch_imported"] is False and result["training_packages"] == []
    torch_model = PoseEstimator.load(smoke_model_workspace / "artifacts" / "merge")
    for path, hyps in zip(photos, result["hypotheses"], strict=True):
        expected = torch_model.predict(path, top_k=3)
        assert len(hyps) == len(expected)
        gap = np.degrees(geodesic_distance(np.asarray(hyps[0][0]), expected[0].rotation))
        assert gap < TOP1_AGREEMENT_DEG, (path, gap)
        assert abs(hyps[0][1] - expected[0].score) < SCORE_TOLERANCE


def test_the_encoder_takes_any_batch(exported, smoke_model_workspace):
    model = load_exported_model(exported)
    S = model.settings.image_size
    crops = np.random.default_rng(0).integers(0, 256, (3, S, S, 3), dtype=np.uint8)
    together = model.feature_maps(crops)
    one_by_one = np.concatenate([model.encoder(crops[i:i + 1]) for i in range(3)])
    assert together.shape == (3, model.settings.d, S // model.settings.stride, S // model.settings.stride)
    np.testing.assert_allclose(together, one_by_one, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(together, axis=1), 1.0, atol=1e-4)


def test_only_the_fast_search_and_only_its_grid(exported):
    with pytest.raises(ValueError, match="mode 'fast' only"):
        PoseEstimator.load(exported, mode="reference")
    with pytest.raises(ValueError, match="other axes"):
        PoseEstimator.load(exported, SearchSettings(azimuth_step_deg=15.0))


def test_a_broken_folder_names_its_file(exported, tmp_path):
    broken = tmp_path / "broken"
    broken.mkdir()
    for name in (ENCODER_ONNX, MESH_FILE, POSE_GRID_FILE):
        (broken / name).write_bytes((exported / name).read_bytes())
    manifest = json.loads((exported / ESTIMATOR_MANIFEST).read_text())
    manifest["settings"]["d"] = manifest["settings"]["d"] + 1
    (broken / ESTIMATOR_MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ArtifactError, match=MESH_FILE):
        load_exported_model(broken)
    (broken / ESTIMATOR_MANIFEST).write_text("{")
    with pytest.raises(ArtifactError, match=ESTIMATOR_MANIFEST):
        PoseEstimator.load(broken)


def test_a_log_tone_encoder_exports_with_its_tone(smoke_model_workspace, tmp_path):
    import shutil

    from meshpose.inference.model import load_category_model, load_encoder, save_encoder
    from meshpose.model.encoder import build_encoder

    folder = tmp_path / "model"
    shutil.copytree(smoke_model_workspace / "artifacts" / "merge", folder)
    encoder, settings = load_encoder(folder / "encoder.pt")
    toned = build_encoder(settings.encoder, d=settings.d, stride=settings.stride, tone="log")
    toned.load_state_dict(encoder.state_dict())
    save_encoder(folder / "encoder.pt", toned, settings.model_copy(update={"input_tone": "log"}))
    target = tmp_path / "exported"
    export_estimator(folder, target)
    S = settings.image_size
    crops = np.random.default_rng(1).integers(0, 256, (2, S, S, 3), dtype=np.uint8)
    torch_maps = load_category_model(folder).feature_maps(crops).numpy()
    np.testing.assert_allclose(load_exported_model(target).feature_maps(crops), torch_maps, atol=1e-4)
    linear_maps = load_category_model(smoke_model_workspace / "artifacts" / "merge").feature_maps(crops).numpy()
    assert np.abs(torch_maps - linear_maps).max() > 1e-2  # the tone changed the features
