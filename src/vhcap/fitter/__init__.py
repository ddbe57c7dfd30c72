"""Offline fitter: two-layer kinematic skeleton fitted to each recorded frame, BVH out (METHOD.md steps 7-11)."""
