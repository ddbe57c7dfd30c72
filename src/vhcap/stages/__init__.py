"""The pipeline's stages, each a pure function over arrays with its numba kernel beside it: silhouettes (background,
segment), the visual hull (carve), head, hands and feet (gvd, skin, track, triangulate, motion_filter, features)."""
