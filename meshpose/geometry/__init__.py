"""Pose conventions (PASCAL3D+ azimuth/elevation/theta and rotation matrices), SO(3) sampling and
distances, view grids."""
