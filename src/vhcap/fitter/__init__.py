"""Offline fitter: two-layer kinematic skeleton fitted to each recorded frame, BVH out (METHOD.md steps 7-11).

Live use, frame by frame: ``Fitter(body, grid, FitParams()).fit_frame(occupancy, features3d, confidence3d)`` ->
:class:`FitResult`; offline: :func:`fit_recording` and :func:`write_outputs` (``vhcap-fit``).
"""

from vhcap.fitter.body import BodyDims, estimate_body, read_body, write_body
from vhcap.fitter.fit import FitParams, FitResult, Fitter
from vhcap.fitter.run import fit_recording, write_outputs

__all__ = ["BodyDims", "FitParams", "FitResult", "Fitter", "estimate_body", "fit_recording", "read_body",
           "write_body", "write_outputs"]
