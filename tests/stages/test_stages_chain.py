"""The whole stage chain on the smoke preset, run once per session, and what each stage must guarantee."""

from __future__ import annotations

import json

import numpy as np
import pytest

from schemas.evaluate import Metrics, PredictionRow
from schemas.generate import VIEWS_NPZ, ViewRow
from schemas.merge import CATEGORY_MESH_NPZ, AlignmentRow
from schemas.npz import read_npz
from schemas.parquet import read_rows
from schemas.segment import SegmentRow
from schemas.train import CalibrationRow
from stages.base import STAGE_NAMES


@pytest.fixture(scope="session")
def chain(smoke_chain):
    return smoke_chain.ws, smoke_chain.params, smoke_chain.opened


@pytest.mark.parametrize("stage", ["train", "merge"])
def test_train_and_merge_never_open_ground_truth(chain, stage):
    ws, _, opened = chain
    assert opened[stage], "the audit hook saw no file opened at all: the test would prove nothing"
    forbidden = [p for p in opened[stage]
                 if "/artifacts/prepare/" in p or "/hidden/" in p]
    assert forbidden == []


def test_evaluate_is_the_stage_that_reads_ground_truth(chain):
    # The same hook sees evaluate open gt_poses: the train/merge check above is not vacuous.
    _, _, opened = chain
    assert any(p.endswith("gt_poses.parquet") for p in opened["evaluate"])


def test_every_stage_writes_a_manifest(chain):
    ws, _, _ = chain
    for name in STAGE_NAMES:
        manifest = json.loads((ws.stage_dir(name) / "manifest.json").read_text())
        assert manifest["stage"] == name
        assert manifest["config"]["base"]["seed"] == 0


def test_view_sets_match_their_table(chain):
    ws, params, _ = chain
    views = read_rows(ws.stage_dir("superres") / "views.parquet", ViewRow)
    segments = read_rows(ws.stage_dir("segment") / "segments.parquet", SegmentRow)
    train_ok = [s.image_id for s in segments if s.split == "train" and s.status == "ok"]
    assert sorted({v.object_id for v in views}) == sorted(train_ok)
    n = params["generate"]["num_views"]
    for oid in train_ok:
        rows = [v for v in views if v.object_id == oid]
        images = read_npz(ws.resolve(rows[0].path), VIEWS_NPZ)["images"]
        assert images.shape[0] == len(rows) == n
        assert images.shape[1] == params["generate"]["image_size"] * params["superres"]["scale"]
        # view 0 is the input view: Δ = (0, 0) and an identity-like nominal pose (camera at az 0, el 0)
        v0 = next(v for v in rows if v.view_index == 0)
        assert (v0.delta_azimuth_deg, v0.delta_elevation_deg) == (0.0, 0.0)


def test_calibration_estimates_the_input_elevation(chain):
    ws, _, _ = chain
    from schemas.generate import TrueViewPoseRow
    from schemas.prepare import GtPoseRow

    calib = {r.object_id: r for r in read_rows(ws.stage_dir("train") / "calibration.parquet", CalibrationRow)}
    gt = {r.image_id: r for r in read_rows(ws.hidden_dir("prepare") / "gt_poses.parquet", GtPoseRow)}
    # the views orbit the elevation the generator assumed: the input's plus the set's orbit tilt
    tilt = {r.object_id: r.orbit_tilt_deg
            for r in read_rows(ws.hidden_dir("generate") / "true_view_poses.parquet", TrueViewPoseRow)}
    errors = [abs(c.elevation_deg - (gt[oid].elevation_deg + tilt[oid])) for oid, c in calib.items()]
    assert calib and max(errors) < 12.0  # smoke sizes: 24 views at 64 px; default sizes do better (BENCHMARKS)
    assert all(c.score >= c.nominal_score for c in calib.values())


def test_merge_outputs_are_consistent(chain):
    ws, _, _ = chain
    rows = read_rows(ws.stage_dir("merge") / "alignments.parquet", AlignmentRow)
    mesh = read_npz(ws.stage_dir("merge") / "category_mesh.npz", CATEGORY_MESH_NPZ)
    assert len(rows) == len(read_rows(ws.stage_dir("train") / "instances.parquet",
                                      __import__("schemas.train", fromlist=["InstanceMeshRow"]).InstanceMeshRow))
    for r in rows:
        R = np.reshape(r.rotation, (3, 3))
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(mesh["features"], axis=1), 1.0, atol=1e-4)


@pytest.mark.parametrize("stage", ["merge", "upper_bound"])
def test_merge_and_the_upper_bound_fit_a_foreground_head_on_their_views(chain, stage):
    """Each model's head, fitted on its own training views over textures, says its training views' object cells
    are the object more often than not and their white surroundings are not."""
    from meshpose.inference.model import load_category_model
    from meshpose.model.backgrounds import foreground_masks
    from stages.catalog.views import view_sets

    ws, _, _ = chain
    model = load_category_model(ws.stage_dir(stage))
    assert model.foreground_head is not None and len(model.foreground_head.weight) == model.settings.d
    views = np.concatenate([vs.images(ws) for vs in view_sets(ws).values()])[:16]
    p = np.stack([model.foreground_head.probabilities(m) for m in model.feature_maps(views)])
    h = p.shape[-1]
    cells = foreground_masks(views).reshape(len(views), h, views.shape[1] // h, h, views.shape[1] // h).mean((2, 4))
    assert p[cells == 1].mean() > 0.5 > p[cells == 0].mean()


def test_evaluate_reports_both_protocols_with_consistent_numbers(chain):
    ws, _, _ = chain
    metrics = Metrics.model_validate_json((ws.root / "artifacts" / "metrics.json").read_text())
    by = {r.protocol: r for r in metrics.results}
    assert set(by) == {"zero_annotation", "upper_bound"}
    preds = read_rows(ws.stage_dir("evaluate") / "predictions.parquet", PredictionRow)
    best = [p for p in preds if p.protocol == "zero_annotation" and p.rank == 0 and not p.aligner]
    assert len(best) == by["zero_annotation"].count
    assert by["zero_annotation"].acc30 == pytest.approx(np.mean([p.error_deg < 30 for p in best]))
    assert by["zero_annotation"].median_deg == pytest.approx(np.median([p.error_deg for p in best]))
    aligner = [p for p in preds if p.aligner and p.rank == 0 and p.protocol == "zero_annotation"]
    assert len(aligner) == 1
    # evaluate.alignment=yaw: the aligner's own prediction, aligned, differs from its truth by no turn about up
    from meshpose.geometry.so3 import nearest_turn_about_up
    from schemas.prepare import GtPoseRow

    truth = {r.image_id: np.reshape(r.rotation, (3, 3))
             for r in read_rows(ws.stage_dir("prepare") / "hidden" / "gt_poses.parquet", GtPoseRow)}
    residual = np.reshape(aligner[0].rotation, (3, 3)).T @ truth[aligner[0].image_id]
    np.testing.assert_allclose(nearest_turn_about_up(residual), np.eye(3), atol=1e-6)
    assert metrics.alignment == "yaw"
    assert (ws.root / "artifacts" / "plots" / "errors.csv").exists()
    assert (ws.stage_dir("evaluate") / "errors.png").exists()


def test_the_input_photo_is_one_more_view_at_the_input_pose_in_its_views_framing(chain):
    ws, _, _ = chain
    from meshpose.model.orbit_calibration import view_silhouettes
    from stages.catalog.images import input_photos
    from stages.catalog.training_views import calibration, stack_views
    from stages.catalog.views import view_sets

    sets = list(view_sets(ws).values())
    size = sets[0].images(ws).shape[1]
    photos = input_photos(ws, [vs.object_id for vs in sets], size)
    images, ids, R, _ = stack_views(ws, sets, calibration(ws))
    with_photo, ids_p, R_p, az_p = stack_views(ws, sets, calibration(ws), photos=photos)
    assert len(with_photo) == len(images) + len(sets)
    start = 0
    for i, vs in enumerate(sets):
        m = len(vs.rows)
        own = slice(start + i, start + i + m)  # the set's views, then its photo
        assert np.array_equal(with_photo[own], images[start:start + m]) and (ids_p[own] == i).all()
        photo, view0 = with_photo[start + i + m], with_photo[start + i]  # view 0 is the input view Δ = (0, 0)
        assert ids_p[start + i + m] == i
        assert az_p[start + i + m] == 0.0 and np.array_equal(az_p[own], vs.deltas_deg[:, 0])
        np.testing.assert_allclose(R_p[start + i + m], R_p[start + i], atol=1e-6)
        a, b = view_silhouettes(np.stack([photo, view0]))
        assert (a & b).sum() / (a | b).sum() > 0.6, vs.object_id  # the generator's framing: same place and size
        start += m


def test_train_merge_and_upper_bound_take_the_input_photo(chain, tmp_path):
    import shutil

    from pipeline.params import resolve_params
    from stages import merge, train, upper_bound
    from stages.base import ConfigError, Workspace

    ws, _, _ = chain
    copy = Workspace(tmp_path / "ws")
    shutil.copytree(ws.root / "artifacts", copy.root / "artifacts")
    def counts(stage):
        return json.loads((ws.stage_dir(stage) / "manifest.json").read_text())["counts"]

    params = resolve_params("smoke", ["train.input_photo=true", "train.epochs=2", "merge.finetune_epochs=1"])
    instances = counts("train")["instances"]
    assert train.run(params, copy).counts["views"] == counts("train")["views"] + instances
    merge.run(params, copy)
    assert upper_bound.run(params, copy).counts["views"] == counts("upper_bound")["views"] + instances
    with pytest.raises(ConfigError, match="input_photo"):
        train.run(resolve_params("smoke", ["train.input_photo=true", "train.view_check=drop"]), copy)


def test_a_flattened_proxy_and_twin_negatives_reach_every_model_and_the_evaluation(chain, tmp_path):
    import shutil

    from pipeline.params import resolve_params
    from stages import evaluate, merge, train, upper_bound
    from stages.base import Workspace

    ws, _, _ = chain
    copy = Workspace(tmp_path / "ws")
    shutil.copytree(ws.root / "artifacts", copy.root / "artifacts")
    params = resolve_params("smoke", ["train.proxy_height=0.5", "train.twin_negative_weight=5", "train.epochs=2",
                                      "merge.finetune_epochs=1"])
    for stage in (train, merge, upper_bound, evaluate):
        stage.run(params, copy)
    radius = params["train"]["icosphere_radius"]
    for mesh in ("train/meshes.npz", "merge/category_mesh.npz", "upper_bound/category_mesh.npz"):
        vertices = np.load(copy.root / "artifacts" / mesh)["vertices"]   # merge's is levelled: norms, not axes
        norms = np.linalg.norm(vertices, axis=1)
        np.testing.assert_allclose([norms.max(), norms.min()], [radius, 0.5 * radius], rtol=1e-3, err_msg=mesh)
    metrics = json.loads((copy.root / "artifacts" / "metrics.json").read_text())
    assert {"zero_annotation", "upper_bound"} <= set(metrics)


def _view_sets_regenerated(chain, tmp_path, override: str):
    """(the chain's view sets, a copy's view sets generated again with ``override``, the copy, num_views)."""
    import shutil

    from pipeline.params import resolve_params
    from stages import generate
    from stages.base import Workspace
    from stages.catalog.views import view_sets

    ws, params, _ = chain
    copy = Workspace(tmp_path / "ws")
    shutil.copytree(ws.root / "artifacts", copy.root / "artifacts")
    generate.run(resolve_params("smoke", [override]), copy)
    return (list(view_sets(ws, "generate").values()), list(view_sets(copy, "generate").values()), copy,
            params["generate"]["num_views"])


def test_the_balanced_view_subset_reaches_the_view_sets(chain, tmp_path):
    from meshpose.geometry.views import paper_view_grid_deg

    spread_sets, balanced_sets, copy, n = _view_sets_regenerated(chain, tmp_path, "generate.view_subset=balanced")
    assert n < 84
    for spread, balanced in zip(spread_sets, balanced_sets, strict=True):
        np.testing.assert_array_equal(spread.deltas_deg, paper_view_grid_deg(n))
        np.testing.assert_array_equal(balanced.deltas_deg, paper_view_grid_deg(n, subset="balanced"))
        assert balanced.images(copy).shape == spread.images(chain[0]).shape


def test_the_orbit_view_grid_reaches_the_view_sets(chain, tmp_path):
    from meshpose.geometry.views import paper_view_grid_deg

    default_sets, orbit_sets, _, n = _view_sets_regenerated(chain, tmp_path, "generate.view_grid=orbit")
    for default, orbit in zip(default_sets, orbit_sets, strict=True):
        np.testing.assert_array_equal(orbit.deltas_deg, paper_view_grid_deg(n, "orbit"))
        far = [int(np.sum(np.abs(vs.deltas_deg[:, 0]) > 90)) for vs in (default, orbit)]
        assert far[1] > far[0], far                          # more views of the far side than the paper's grid


@pytest.fixture
def plain_merge(chain, tmp_path):
    """A copy of the chain's workspace with merge run again plainly (no hulls, no fine-tune, no levelling): (the
    copy, merge's counts, its alignment rows by mesh index, in the file's order)."""
    import shutil

    from pipeline.params import resolve_params
    from stages import merge
    from stages.base import Workspace

    ws, _, _ = chain
    copy = Workspace(tmp_path / "ws")
    shutil.copytree(ws.root / "artifacts", copy.root / "artifacts")
    plain = merge.run(resolve_params("smoke", ["merge.finetune_epochs=0", "merge.level_frame=false"]), copy)
    rows = {r.mesh_index: r for r in read_rows(copy.stage_dir("merge") / "alignments.parquet", AlignmentRow)}
    return copy, plain.counts, rows


@pytest.mark.parametrize("mode", ["flips", "register"])
def test_hull_alignment_turns_and_refines_the_alignments_it_picks_and_averages_the_meshes_again(plain_merge,
                                                                                              monkeypatch, mode):
    from scipy.spatial.transform import Rotation

    from meshpose.model import hull_alignment
    from meshpose.model.alignment import flip_about_up
    from meshpose.model.merge import category_from_alignments
    from pipeline.params import resolve_params
    from stages import merge
    from stages.catalog.models import instance_meshes

    copy, plain_counts, before = plain_merge
    anchor = plain_counts["anchor"]
    turn = next(i for i, r in before.items() if r.merged and i != anchor)
    seen = {}

    def pick(points, anchor_index):
        seen.update(points=points, anchor=anchor_index)
        flips = np.zeros(len(points), bool)
        flips[turn] = True
        return flips, None

    tilt = Rotation.from_euler("x", 10.0, degrees=True).as_matrix()

    def register(points, anchor_index):
        np.testing.assert_allclose(points[turn], seen["points"][turn] @ flip_about_up(np.eye(3)).T)  # turned first
        added = np.tile(np.eye(3), (len(points), 1, 1))
        added[turn] = tilt
        return added

    monkeypatch.setattr(hull_alignment, "hull_flip_labels", pick)
    monkeypatch.setattr(hull_alignment, "registered_rotations", register)
    params = resolve_params("smoke", ["merge.finetune_epochs=0", f"merge.hull_alignment={mode}",
                                      "merge.hull_min_asymmetry=0", "merge.level_frame=false"])  # gate: below
    counts = merge.run(params, copy).counts
    after = {r.mesh_index: r for r in read_rows(copy.stage_dir("merge") / "alignments.parquet", AlignmentRow)}
    assert seen["anchor"] == anchor and counts["hull_flipped"] == 1
    assert all(len(p) > 100 for i, p in enumerate(seen["points"]) if before[i].merged)  # every merged hull carved
    R = np.stack([np.reshape(before[i].rotation, (3, 3)) for i in sorted(before)])
    for i, row in after.items():
        assert row.hull_flipped == (i == turn)
        assert row.hull_registration_deg == pytest.approx(10.0 if i == turn and mode == "register" else 0.0)
    R[turn] = flip_about_up(R[turn])
    if mode == "register":
        R[turn] = tilt @ R[turn]
    for i, row in after.items():
        np.testing.assert_allclose(np.reshape(row.rotation, (3, 3)), R[i], atol=1e-12)
    meshes = instance_meshes(copy)
    expected = category_from_alignments(meshes.vertices, meshes.features, R, [before[i].merged for i in sorted(before)],
                                        anchor).numpy()
    got = read_npz(copy.stage_dir("merge") / "category_mesh.npz", CATEGORY_MESH_NPZ)["features"]
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_hull_alignment_keeps_the_features_alignments_when_the_hulls_cannot_tell_front_from_back(plain_merge,
                                                                                                  monkeypatch):
    from meshpose.model import hull_alignment
    from pipeline.params import resolve_params
    from stages import merge

    copy, plain_counts, rows_by_mesh = plain_merge
    before = list(rows_by_mesh.values())
    assert "hulls_used" in plain_counts and not plain_counts["hulls_used"]
    assert all(r.hull_asymmetry is None for r in before)        # 'none' measures nothing

    def turn_all(points, anchor_index):
        return np.array([len(p) > 0 for p in points]) & (np.arange(len(points)) != anchor_index), None

    monkeypatch.setattr(hull_alignment, "hull_flip_labels", turn_all)
    runs = {}
    for gate in (0.0, 1.0):                                     # 1.0: above any margin, (turned − as is)/(sum) < 1
        params = resolve_params("smoke", ["merge.finetune_epochs=0", "merge.hull_alignment=flips",
                                          f"merge.hull_min_asymmetry={gate}", "merge.level_frame=false"])
        counts = merge.run(params, copy).counts
        runs[gate] = (counts, read_rows(copy.stage_dir("merge") / "alignments.parquet", AlignmentRow))
    merged = [r.merged for r in before]
    for gate, (counts, rows) in runs.items():
        asymmetry = np.array([np.nan if r.hull_asymmetry is None else r.hull_asymmetry for r in rows])
        assert np.isfinite(asymmetry[merged]).all() and np.isnan(asymmetry[~np.array(merged)]).all()
        assert counts["hull_asymmetry_x1000"] == round(1000 * float(np.median(asymmetry[merged])))
        assert counts["hulls_used"] == (gate == 0.0)
    assert runs[0.0][0]["hull_flipped"] == sum(merged) - 1
    assert runs[1.0][0]["hull_flipped"] == 0
    for a, b in zip(before, runs[1.0][1], strict=True):
        assert a.rotation == b.rotation and not b.hull_flipped


def test_merge_keeps_each_merged_instances_hull_in_the_category_frame(chain):
    """category_hull.npz holds one hull per merged instance, each the instance's own carving (voxel centres of
    hull_points' grid) turned by its alignment into the category frame."""
    from schemas.merge import read_category_hull

    ws, _, _ = chain
    rows = sorted(read_rows(ws.stage_dir("merge") / "alignments.parquet", AlignmentRow), key=lambda r: r.mesh_index)
    hulls = read_category_hull(ws.stage_dir("merge") / "category_hull.npz")
    merged = [r for r in rows if r.merged]
    assert len(hulls) == len(merged) and all(len(h) > 50 for h in hulls)
    step = 1.2 / 39  # hull_points' default grid: 40 voxels over [−0.6, 0.6]
    for row, hull in zip(merged, hulls, strict=True):
        instance_frame = hull.astype(np.float64) @ np.reshape(row.rotation, (3, 3))  # X_instance = Rᵀ·X_category
        on_grid = (instance_frame + 0.6) / step
        np.testing.assert_allclose(on_grid, np.round(on_grid), atol=1e-3)


def test_the_upper_bounds_hulls_posed_at_the_true_poses_cover_the_test_masks(chain):
    """The upper bound's hulls (carved from exact views at true poses, object frame), posed at each test image's
    true rotation, cover segment's mask in the known crop better than posed turned 180° about up or tilted 40°
    (ties projection, crops and masks together; a flipped axis or a wrong crop transform fails it)."""
    from meshpose.geometry.pose import rot_x
    from meshpose.inference.model import load_category_model
    from meshpose.inference.silhouette import silhouette_agreement
    from meshpose.model.alignment import flip_about_up
    from stages.catalog.test_split import test_set

    ws, params, _ = chain
    model = load_category_model(ws.stage_dir("upper_bound"))
    assert model.hulls is not None and len(model.hulls) == params["prepare"]["num_train"]
    tests = test_set(ws, params["base"]["category"])
    masks = tests.known_masks(model.camera)
    right, turned, tilted = [], [], []
    for R, mask in zip(tests.rotations, masks, strict=True):
        assert mask is not None and mask.any()
        poses = np.stack([R, R @ flip_about_up(np.eye(3)), rot_x(np.radians(40.0)) @ R])
        a = silhouette_agreement(model.hulls, poses, mask, model.camera)
        right.append(a[0]), turned.append(a[1]), tilted.append(a[2])
    assert np.mean(right) > 0.7
    assert np.mean(right) > np.mean(turned) + 0.02 and np.mean(right) > np.mean(tilted) + 0.1


def test_level_frame_turns_the_finished_model_rigidly_by_the_levelling(plain_merge):
    """merge.level_frame: the finished model is turned by L, the levelling of the merge's own alignments: every
    alignment becomes L·R, the vertices and the hulls L·X, and each feature stays on its vertex; off, nothing
    moves (the plain merge's manifest has no levelling)."""
    from meshpose.model.merge import levelling_rotation
    from pipeline.params import resolve_params
    from schemas.merge import read_category_hull
    from stages import merge

    copy, plain_counts, before = plain_merge
    R = np.stack([np.reshape(before[i].rotation, (3, 3)) for i in sorted(before)])
    merged = np.array([before[i].merged for i in sorted(before)])
    mesh_before = read_npz(copy.stage_dir("merge") / "category_mesh.npz", CATEGORY_MESH_NPZ)
    hulls_before = read_category_hull(copy.stage_dir("merge") / "category_hull.npz")
    assert "levelled_x10deg" not in plain_counts
    counts = merge.run(resolve_params("smoke", ["merge.finetune_epochs=0", "merge.level_frame=true"]), copy).counts
    L = levelling_rotation(R, merged)
    assert counts["levelled_x10deg"] == round(10 * np.degrees(np.arccos(L[2, 2]))) > 0
    after = {r.mesh_index: r for r in read_rows(copy.stage_dir("merge") / "alignments.parquet", AlignmentRow)}
    for i, row in after.items():
        np.testing.assert_allclose(np.reshape(row.rotation, (3, 3)), L @ R[i], atol=1e-12)
    mesh = read_npz(copy.stage_dir("merge") / "category_mesh.npz", CATEGORY_MESH_NPZ)
    np.testing.assert_allclose(mesh["vertices"], mesh_before["vertices"] @ L.T, atol=1e-6)
    np.testing.assert_array_equal(mesh["features"], mesh_before["features"])
    np.testing.assert_array_equal(mesh["faces"], mesh_before["faces"])
    for a, b in zip(hulls_before, read_category_hull(copy.stage_dir("merge") / "category_hull.npz"), strict=True):
        np.testing.assert_allclose(b, a @ L.T, atol=1e-5)
