"""USD boundary: reading sources and targets, writing result layers (pxr; never torch)."""
