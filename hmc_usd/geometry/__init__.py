"""Geometry: meshes, normalisation, closest points, coarsening, graphs, skinning maths.

numpy / scipy / trimesh / fast-simplification / libigl only — no pxr, no torch.
"""
