"""The fixed-wing UAS case study: the Aerosonde of Beard & McLain, in closed loop."""

from __future__ import annotations

from lftgym.systems.uas.actuators import Actuators
from lftgym.systems.uas.aerodynamics import (CONTROL_NAMES, air_data, forces_moments,
                                             lift_drag_coefficients, wind_to_body)
from lftgym.systems.uas.closed_loop import ClosedLoop, Flight, LoopState, Segment, linear_eom_step
from lftgym.systems.uas.controller import TrackingController, default_controller, design_controller
from lftgym.systems.uas.envelope import default_envelope
from lftgym.systems.uas.eom import INPUT_NAMES, STATE_NAMES, eom, eom_derivative
from lftgym.systems.uas.flight import run_flight
from lftgym.systems.uas.params import AEROSONDE, AerosondeParams
from lftgym.systems.uas.propulsion import propeller
from lftgym.systems.uas.sensors import SensorNoise
from lftgym.systems.uas.trim import Trim, format_trim, trim
from lftgym.systems.uas.wind import (DRYDEN_INTENSITIES, DiscreteDryden, DrydenParams, dryden_filter,
                                     dryden_params)

__all__ = [
    "AEROSONDE", "Actuators", "AerosondeParams", "CONTROL_NAMES", "DRYDEN_INTENSITIES",
    "DiscreteDryden", "DrydenParams", "INPUT_NAMES", "STATE_NAMES", "SensorNoise", "Trim",
    "air_data", "dryden_filter", "dryden_params", "eom", "eom_derivative", "forces_moments",
    "format_trim", "lift_drag_coefficients", "propeller", "trim", "wind_to_body",
    # closed loop of the case study (controller, reference, simulator, envelope, demo flight)
    "ClosedLoop", "Flight", "LoopState", "Segment", "TrackingController", "default_controller",
    "default_envelope", "design_controller", "linear_eom_step", "run_flight",
]
