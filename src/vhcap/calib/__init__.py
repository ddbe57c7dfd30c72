"""Cameras and rig files (aniposelib's TOML layout), the geometry every other stage relies on."""

from __future__ import annotations

from vhcap.calib.camera import Camera
from vhcap.calib.rig import Rig, RigError, dumps_rig, load_rig, loads_rig, save_rig

__all__ = ["Camera", "Rig", "RigError", "dumps_rig", "load_rig", "loads_rig", "save_rig"]
