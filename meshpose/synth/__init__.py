"""The synthetic world: procedural shapes, CAD mesh folders, "real" photos, the Zero-1-to-3 emulator."""

from meshpose.synth.emulator import (
    EmulatedViews,
    EmulatorNoise,
    apply_appearance_defects,
    emulate_views,
    render_views,
    sample_view_rotations,
)
from meshpose.synth.mesh_folder import MESH_SUFFIXES, decimate_by_vertex_clustering, load_mesh_file, load_mesh_folder
from meshpose.synth.scene import SceneCamera, clutter_background, render_scene, sample_principal
from meshpose.synth.shapes import CATEGORY_GENERATORS, Shape, make_shape, normalize_to_object_frame

__all__ = [
    "Shape",
    "make_shape",
    "normalize_to_object_frame",
    "CATEGORY_GENERATORS",
    "MESH_SUFFIXES",
    "load_mesh_folder",
    "load_mesh_file",
    "decimate_by_vertex_clustering",
    "SceneCamera",
    "render_scene",
    "sample_principal",
    "clutter_background",
    "EmulatorNoise",
    "EmulatedViews",
    "emulate_views",
    "sample_view_rotations",
    "render_views",
    "apply_appearance_defects",
]
