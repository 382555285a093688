"""`pipeline predict` on a smoke-trained model (trained once per session): JSON, Parquet and overlay PNG per
image, bad images reported and skipped, exit codes, --box and --alignment; and the `pipeline.api` imports."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from schemas.parquet import read_rows


@pytest.fixture(scope="session")
def workspace(smoke_model_workspace) -> Path:
    return smoke_model_workspace


@pytest.fixture
def images(workspace) -> list[Path]:
    return [workspace / "artifacts" / "prepare" / "images" / f"test_0000{i}.png" for i in range(2)]


def test_api_exports():
    from meshpose.inference.predictor import PoseEstimator as Impl
    from meshpose.inference.search import PoseHypothesis as Original
    from pipeline.api import PoseEstimator, PoseHypothesis

    assert PoseEstimator is Impl and PoseHypothesis is Original
    assert callable(PoseEstimator.load)


def test_help_lists_the_options(cli):
    result = cli("predict", "--help")
    assert result.exit_code == 0, result.output
    for option in ("--model", "--out", "--top-k", "--box", "--alignment"):
        assert option in result.output


def test_predict_writes_json_parquet_and_overlays_and_skips_bad_files(cli, workspace, images, tmp_path):
    from pipeline.predict import PredictRow

    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    out = tmp_path / "out"
    result = cli("predict", images[0], bad, images[1], "--model", workspace / "artifacts" / "merge",
                 "--out", out, "--top-k", "3")
    assert result.exit_code == 0, result.output
    assert "skipped" in result.output and "broken.png" in result.output
    assert not (out / "broken_pose.json").exists()
    counts = {}
    for image in images:
        record = json.loads((out / f"{image.stem}_pose.json").read_text())
        assert record["image"] == str(image) and record["frame"] == "learned category frame"
        hyps = record["hypotheses"]
        assert 1 <= len(hyps) <= 3 and [h["rank"] for h in hyps] == list(range(len(hyps)))
        counts[str(image)] = len(hyps)
        assert [h["score"] for h in hyps] == sorted((h["score"] for h in hyps), reverse=True)
        R = np.asarray(hyps[0]["rotation"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert record["crop"]["located_by"] == "threshold"
        picture = cv2.imread(str(out / f"{image.stem}_pose.png"))
        original = cv2.imread(str(image))
        assert picture is not None and picture.shape == original.shape
        assert np.any(picture != original)
    rows = read_rows(out / "predictions.parquet", PredictRow)
    assert len(rows) == sum(counts.values())
    assert sorted({r.image for r in rows}) == sorted(str(p) for p in images)
    first = [r for r in rows if r.image == str(images[0])]
    assert [r.rank for r in first] == list(range(counts[str(images[0])]))
    record = json.loads((out / f"{images[0].stem}_pose.json").read_text())
    np.testing.assert_allclose(first[0].rotation, np.ravel(record["hypotheses"][0]["rotation"]), atol=1e-12)
    assert first[0].azimuth_deg == pytest.approx(record["hypotheses"][0]["azimuth_deg"])


def test_box_alignment_and_workspace_root(cli, workspace, images, tmp_path):
    from scipy.spatial.transform import Rotation

    from pipeline.predict import PredictRow

    A = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    (tmp_path / "align.json").write_text(json.dumps({"alignment": A.tolist()}))
    plain, aligned = tmp_path / "plain", tmp_path / "aligned"
    assert cli("predict", images[0], "--model", workspace, "--out", plain, "--top-k", "1",
               "--box", "31,38,111,90").exit_code == 0
    result = cli("predict", images[0], "--model", workspace, "--out", aligned, "--top-k", "1",
                 "--box", "31,38,111,90", "--alignment", tmp_path / "align.json")
    assert result.exit_code == 0, result.output
    record = json.loads((aligned / f"{images[0].stem}_pose.json").read_text())
    assert record["crop"]["located_by"] == "box" and record["crop"]["box"] == [31, 38, 111, 90]
    assert record["frame"].startswith("object frame")
    p = read_rows(plain / "predictions.parquet", PredictRow)[0]
    a = read_rows(aligned / "predictions.parquet", PredictRow)[0]
    np.testing.assert_allclose(np.reshape(a.rotation, (3, 3)), np.reshape(p.rotation, (3, 3)) @ A, atol=1e-6)


def test_no_usable_image_exits_1_and_bad_options_exit_2(cli, workspace, tmp_path):
    bad = tmp_path / "empty.png"
    bad.write_bytes(b"")
    white = tmp_path / "white.png"
    cv2.imwrite(str(white), np.full((64, 64, 3), 255, np.uint8))
    result = cli("predict", bad, white, "--model", workspace, "--out", tmp_path / "o")
    assert result.exit_code == 1
    assert "empty" in result.output and "no object located" in result.output
    assert not (tmp_path / "o" / "predictions.parquet").exists()
    assert cli("predict", white, "--model", tmp_path / "missing").exit_code == 2
    assert cli("predict", white, "--model", workspace, "--box", "1,2,3").exit_code == 2
    assert cli("predict", white, "--model", workspace, "--crop-fit", "0.7,x").exit_code == 2
    assert cli("predict", white, "--model", workspace, "--crop-fit", "3").exit_code == 2


def test_crop_fit_option_fixes_the_fit(cli, workspace, images, tmp_path):
    result = cli("predict", images[0], "--model", workspace, "--out", tmp_path, "--top-k", "1", "--crop-fit", "0.66")
    assert result.exit_code == 0, result.output
    record = json.loads((tmp_path / f"{images[0].stem}_pose.json").read_text())
    assert record["crop"]["fit"] == 0.66


@pytest.mark.parametrize("kind", ["rotation", "yaw"])
def test_align_writes_the_file_predict_reads_and_predict_then_returns_the_given_pose(cli, workspace, images,
                                                                                      tmp_path, kind):
    """`pipeline align` composes A from the photo's prediction and the user's angles; predicting the same photo
    with --alignment A gives those angles back (the aligned best hypothesis is the user's pose) — with --kind
    yaw the azimuth only, A a turn about up, the photo's own elevation and roll kept."""
    out = tmp_path / "A.json"
    result = cli("align", images[0], "--azimuth", "120", "--elevation", "15", "--theta", "-5",
                 "--model", workspace / "artifacts" / "merge", "--out", out, "--kind", kind)
    assert result.exit_code == 0, result.output
    record = json.loads(out.read_text())
    A = np.asarray(record["alignment"])
    np.testing.assert_allclose(A @ A.T, np.eye(3), atol=1e-9)
    assert record["from"]["azimuth_deg"] == 120.0 and record["from"]["kind"] == kind
    picture = cv2.imread(str(out.with_suffix(".png")))
    assert picture is not None and picture.shape == cv2.imread(str(images[0])).shape
    predicted = tmp_path / "pred"
    result = cli("predict", images[0], "--model", workspace / "artifacts" / "merge", "--out", predicted,
                 "--alignment", out, "--top-k", "1")
    assert result.exit_code == 0, result.output
    best = json.loads((predicted / f"{images[0].stem}_pose.json").read_text())["hypotheses"][0]
    if kind == "rotation":
        assert abs((best["azimuth_deg"] - 120.0 + 180.0) % 360.0 - 180.0) < 0.5
        assert abs(best["elevation_deg"] - 15.0) < 0.5 and abs(best["theta_deg"] + 5.0) < 0.5
        return
    # the turn about up nearest the whole rotation: the azimuth close to the user's, not exact when the photo's
    # prediction is tilted
    assert abs((best["azimuth_deg"] - 120.0 + 180.0) % 360.0 - 180.0) < 3.0
    np.testing.assert_allclose(A[2], [0, 0, 1], atol=1e-12)
    from meshpose.geometry.pose import rotmat_to_pascal_pose

    learned = np.reshape(record["from"]["learned_rotation"], (3, 3))
    _, elevation, theta = np.degrees(rotmat_to_pascal_pose(learned))
    assert abs(best["elevation_deg"] - elevation) < 0.5 and abs(best["theta_deg"] - theta) < 0.5
    result = cli("align", images[0], "--azimuth", "120", "--elevation", "15", "--model",
                 workspace / "artifacts" / "merge", "--out", out, "--kind", "tilt")
    assert result.exit_code == 2 and "--kind" in result.output


def test_export_estimator_cli_writes_a_folder_predict_runs(cli, workspace, images, tmp_path):
    target = tmp_path / "estimator"
    result = cli("export", "estimator", "--from", workspace, "--to", target)
    assert result.exit_code == 0, result.output
    assert "MiB" in result.output and (target / "estimator.json").is_file()
    torch_out, onnx_out = tmp_path / "torch", tmp_path / "onnx"
    for model, out in ((workspace / "artifacts" / "merge", torch_out), (target, onnx_out)):
        result = cli("predict", images[0], "--model", model, "--out", out, "--top-k", "1")
        assert result.exit_code == 0, result.output
    a, b = (json.loads((o / f"{images[0].stem}_pose.json").read_text())["hypotheses"][0] for o in (torch_out,
                                                                                                     onnx_out))
    np.testing.assert_allclose(a["rotation"], b["rotation"], atol=1e-3)
    result = cli("export", "estimator", "--from", tmp_path / "nothing", "--to", tmp_path / "x")
    assert result.exit_code == 2 and "nothing" in result.output
