"""Physics: kinematics, the vehicle with current, thrusters and faults (pure JAX)."""

from .current import FEASIBLE_AMPLITUDE, PAPER_AMPLITUDE, OceanCurrent, inertial_current, paper_current
from .kinematics import AXES, kinematics, kinematics_inv
from .thrusters import (FAULT_TYPES, N_FAULT_SLOTS, N_THRUSTERS, PAPER_FAULT_PARAMETERS, U_MAX, FaultProfile,
                        abrupt_fault, fault_effectiveness, fault_profile, fault_slot, incipient_fault,
                        intermittent_fault, no_fault, paper_fault, thruster_matrix)
from .vehicle import VehicleParams, coriolis, nominal_vehicle, perturb

__all__ = ["FEASIBLE_AMPLITUDE", "PAPER_AMPLITUDE", "OceanCurrent", "inertial_current", "paper_current", "AXES",
           "kinematics", "kinematics_inv", "FAULT_TYPES", "N_FAULT_SLOTS", "N_THRUSTERS", "PAPER_FAULT_PARAMETERS",
           "U_MAX", "FaultProfile", "abrupt_fault", "fault_effectiveness", "fault_profile", "fault_slot",
           "incipient_fault", "intermittent_fault", "no_fault", "paper_fault", "thruster_matrix", "VehicleParams",
           "coriolis", "nominal_vehicle", "perturb"]
