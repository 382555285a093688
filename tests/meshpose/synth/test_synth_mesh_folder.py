"""Mesh folders: small .off/.obj files written here load normalised, decimated, coloured; broken inputs error."""

import numpy as np
import pytest
import trimesh

from meshpose.synth.mesh_folder import (
    BODY_COLOR,
    FRONT_TINT,
    cluster_vertices,
    decimate_by_vertex_clustering,
    load_mesh_folder,
)

BOX_CORNERS = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
BOX_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def write_off(path, vertices, faces):
    lines = ["OFF", f"{len(vertices)} {len(faces)} 0"]
    lines += [" ".join(f"{c:.6f}" for c in v) for v in vertices]
    lines += ["3 " + " ".join(str(i) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")


def write_obj(path, vertices, faces):
    lines = [f"v {v[0]:.6f} {v[1]:.6f} {v[2]:.6f}" for v in vertices]
    lines += ["f " + " ".join(str(i + 1) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "car"
    d.mkdir()
    # a 2 × 6 × 1 box away from the origin: normalised it is 1/3 × 1 × 1/6, centred
    write_off(d / "a_box.off", BOX_CORNERS * [2, 6, 1] + [5, -3, 7], BOX_FACES)
    sphere = trimesh.creation.icosphere(subdivisions=3)  # 1280 faces, radius 1
    write_obj(d / "b_sphere.obj", sphere.vertices * [1, 2, 1] + 3, sphere.faces)
    (d / "notes.txt").write_text("not a mesh")
    return d


def test_folder_loads_sorted_normalised_shapes(folder):
    shapes = load_mesh_folder(folder)
    assert [s.name for s in shapes] == ["a_box", "b_sphere"]
    assert all(s.category == "car" for s in shapes)  # default category: the folder's name
    box = shapes[0]
    np.testing.assert_allclose(box.vertices.min(0), [-1 / 6, -0.5, -1 / 12], atol=1e-6)
    np.testing.assert_allclose(box.vertices.max(0), [1 / 6, 0.5, 1 / 12], atol=1e-6)
    assert box.num_faces == 12
    for s in shapes:
        assert s.vertices.dtype == np.float32 and s.faces.dtype == np.int64 and s.face_colors.dtype == np.float32
        assert s.faces.max() < len(s.vertices) and s.face_colors.shape == s.faces.shape


def test_no_rotation_is_applied(tmp_path):
    write_off(tmp_path / "long_x.off", BOX_CORNERS * [6, 1, 2], BOX_FACES)
    (s,) = load_mesh_folder(tmp_path, category="bus")
    np.testing.assert_allclose(np.ptp(s.vertices, axis=0), [1, 1 / 6, 1 / 3], atol=1e-6)
    assert s.category == "bus"


@pytest.mark.parametrize("decimation", ["cluster", "quadric"])
def test_decimation_keeps_at_most_max_faces_and_the_shape(folder, decimation):
    sphere = load_mesh_folder(folder, max_faces=300, decimation=decimation)[1]
    assert 50 < sphere.num_faces <= 300
    np.testing.assert_allclose(np.ptp(sphere.vertices, axis=0), [0.5, 1.0, 0.5], atol=0.05)
    # still an ellipsoid with semi-axes (0.25, 0.5, 0.25): the vertices lie near its surface
    r = np.linalg.norm(sphere.vertices / [0.25, 0.5, 0.25], axis=1)
    assert np.all(np.abs(r - 1) < 0.15)
    undecimated = load_mesh_folder(folder, max_faces=2000)[1]
    assert undecimated.num_faces == 1280


def test_quadric_decimation_keeps_a_closed_surface_closed(folder, caplog):
    """On a closed, manifold mesh quadric decimation reaches the budget itself (no fallback logged) and the
    result is still watertight; clustering's vertex merging gives no such promise."""
    sphere = load_mesh_folder(folder, max_faces=300, decimation="quadric")[1]
    assert "vertex clustering instead" not in caplog.text
    assert trimesh.Trimesh(sphere.vertices, sphere.faces).is_watertight


def test_quadric_that_misses_the_budget_falls_back_and_says_so(folder, caplog, monkeypatch):
    """Quadric decimation can stop above the budget (it does on the PASCAL3D+ CAD soups, BENCHMARKS.md): the
    loader then clusters and names the file in its log."""
    monkeypatch.setattr(trimesh.Trimesh, "simplify_quadric_decimation", lambda self, **kw: self)
    sphere = load_mesh_folder(folder, max_faces=300, decimation="quadric")[1]
    assert sphere.num_faces <= 300
    assert "b_sphere.obj: quadric decimation stopped at 1280 faces (> 300)" in caplog.text


def test_an_unknown_decimation_is_refused(folder):
    with pytest.raises(ValueError, match="decimation must be one of"):
        load_mesh_folder(folder, decimation="fast")


def test_front_faces_are_darker(folder):
    sphere = load_mesh_folder(folder)[1]
    y = sphere.vertices[sphere.faces, 1].mean(1)
    front = y < -0.35
    assert front.any() and (~front).any()
    body = np.asarray(BODY_COLOR, np.float32)
    np.testing.assert_allclose(sphere.face_colors[front], np.tile(body * FRONT_TINT, (int(front.sum()), 1)), atol=1e-6)
    np.testing.assert_allclose(sphere.face_colors[~front], np.tile(body, (int((~front).sum()), 1)), atol=1e-6)


def test_single_file_path(folder):
    (s,) = load_mesh_folder(folder / "a_box.off")
    assert s.name == "a_box" and s.category == "car"


def test_unreadable_file_error_names_the_file(tmp_path):
    write_off(tmp_path / "good.off", BOX_CORNERS, BOX_FACES)
    (tmp_path / "broken.off").write_text("this is not an OFF file\n1 2 3\n")
    with pytest.raises(ValueError, match="broken.off"):
        load_mesh_folder(tmp_path)


def test_file_without_faces_error_names_the_file(tmp_path):
    (tmp_path / "empty.obj").write_text("# nothing here\n")
    with pytest.raises(ValueError, match="empty.obj"):
        load_mesh_folder(tmp_path)


def test_empty_folder_errors(tmp_path):
    with pytest.raises(ValueError, match="no mesh files"):
        load_mesh_folder(tmp_path)
    (tmp_path / "readme.txt").write_text("x")
    with pytest.raises(ValueError, match=str(tmp_path.name)):
        load_mesh_folder(tmp_path)
    with pytest.raises(FileNotFoundError):
        load_mesh_folder(tmp_path / "missing")


def test_cluster_vertices_merges_close_vertices_and_drops_collapsed_faces():
    v = np.array([[0, 0, 0], [0.01, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [1, 2, 3]])
    nv, nf = cluster_vertices(v, f, cell=0.1)
    assert len(nv) == 3 and len(nf) == 1  # face 0 collapsed; faces 1 and 2 became the same triangle
    np.testing.assert_allclose(np.sort(nv[nf[0]], axis=0)[0], [0.0, 0, 0], atol=0.006)
    np.testing.assert_allclose(nv[nf[0]].mean(0), [(0.005 + 1) / 3, 1 / 3, 0], atol=1e-9)


def test_decimate_by_vertex_clustering_reaches_budget():
    sphere = trimesh.creation.icosphere(subdivisions=4)  # 5120 faces
    v, f = decimate_by_vertex_clustering(sphere.vertices, sphere.faces, 400)
    assert len(f) <= 400 and f.max() < len(v)
    assert np.all(np.abs(np.linalg.norm(v, axis=1) - 1) < 0.15)
