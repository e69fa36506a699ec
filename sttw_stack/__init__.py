"""sttw_stack: the core of the STTW drift stack (pure Python + CasADi; no hardware, no MuJoCo).

Conventions (docs/architecture.md): SI units and radians; the paper's body frame o-xyz at the
rear contact point (x forward, y right, z down); right-hand signs (positive yaw rate turns
right, positive roll leans right, positive steer turns the front wheel right; forward
rolling wheel speeds are negative); integer nanosecond timestamps from an injected clock.
"""

from sttw_stack.core.params import ParamsError, VehicleParams, load_params

__all__ = ["ParamsError", "VehicleParams", "load_params"]
__version__ = "0.1.0"
