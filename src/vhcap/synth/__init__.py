"""The synthetic capture studio: renders takes (videos, backgrounds, rig, truth) that tests, benchmarks and the demo use.

- :mod:`vhcap.synth.body`     the person: skeleton, capsules and ellipsoids, true occupancy
- :mod:`vhcap.synth.motions`  init pose, built-in motions, BVH clips retargeted onto the body
- :mod:`vhcap.synth.appearance` the appearance matrix: clothes, skin, hair, lighting, floor, camera model
- :mod:`vhcap.synth.render`   the ray-cast renderer (numba)
- :mod:`vhcap.synth.studio`   room, cameras, lamps, floors, camera model, take writer
- :mod:`vhcap.synth.sheet`    contact sheets
"""

from __future__ import annotations

from vhcap.synth.appearance import MATRIX, Appearance, matrix_settings
from vhcap.synth.studio import TakeSettings, make_take, studio_rig

__all__ = ["MATRIX", "Appearance", "TakeSettings", "make_take", "matrix_settings", "studio_rig"]
