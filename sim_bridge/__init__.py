"""MuJoCo virtual bike: the STTW robot as independent ground truth.

Shares no code with :mod:`sttw_stack.model` on purpose: it must be able to prove the
drift model wrong. Public API:

- :func:`build_model` (MJCF from VehicleParams, compiled), :func:`robot_xml`, :func:`scene_xml`
- :class:`Plant` (the plant in the paper's frames and signs; its truth is
  :class:`sttw_stack.core.msgs.GroundTruth`, its ideal IMU :class:`sttw_stack.core.msgs.ImuSample`
  and :class:`sttw_stack.core.msgs.AttitudeSample`)
- :mod:`sim_bridge.plant.frames`: MuJoCo world vs the paper's world, the Z-X-Y attitude, FRD
- floors: :class:`UniformFloor`, :class:`TileFloor`, :class:`PatchFloor`, :class:`TimedFloor` (in time)
- :class:`ActuatorLimits`, :class:`SimOptions`, :func:`measure_table_one`
"""

import os

# MuJoCo picks its OpenGL back-end when it is first imported. The stack renders offscreen
# (pictures, no windows), and EGL works on CPUs without a display; a user's own setting wins.
os.environ.setdefault("MUJOCO_GL", "egl")

from sim_bridge.plant import (
    floors,  # noqa: E402
    frames,  # noqa: E402
)
from sim_bridge.plant.floors import Floor, PatchFloor, TileFloor, TimedFloor, UniformFloor  # noqa: E402
from sim_bridge.plant.measure import measure_table_one  # noqa: E402
from sim_bridge.plant.mjcf import ActuatorLimits, SimOptions, build_model, robot_xml, scene_xml  # noqa: E402
from sim_bridge.plant.mujoco_plant import Plant  # noqa: E402

__all__ = [
    "ActuatorLimits",
    "Floor",
    "PatchFloor",
    "Plant",
    "SimOptions",
    "TileFloor",
    "TimedFloor",
    "UniformFloor",
    "build_model",
    "floors",
    "frames",
    "measure_table_one",
    "robot_xml",
    "scene_xml",
]
