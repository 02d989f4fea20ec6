"""Geometry: meshes, normalisation, closest points, coarsening, graphs, skinning maths.

numpy / scipy / trimesh / fast-simplification only — no pxr, no torch.
"""
