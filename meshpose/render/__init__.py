"""Pure-torch rasterisation and flat shading of triangle meshes (camera convention: docs/ARCHITECTURE.md)."""

from meshpose.render.rasterizer import Fragments, interpolate, rasterize
from meshpose.render.shading import RenderOutput, face_normals, object_to_camera, render_mesh

__all__ = ["Fragments", "rasterize", "interpolate", "RenderOutput", "render_mesh", "object_to_camera", "face_normals"]
