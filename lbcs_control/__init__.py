"""lbcs_control: the switched Lyapunov-based velocity controllers, pure vectorised math.

Shape convention: n vehicles, positions (n, 2), headings (n,); m landmarks plus the target
give m + 1 subsystems, p is 1-based. No I/O, no clock, no globals.
"""

from .controller import ControlOutput, evaluate
from .params import FORMS, ControlParams, Noise
from .potentials import (
    attraction_to_centroid, centroid, gradient_reference, landmark_attraction, lyapunov,
    lyapunov_all, obstacle_avoidance, pair_avoidance, target_attraction,
)
from .steering import kappa, phi_max_paper, steering_angle_needed, steering_laws, turn_rate_bound
from .switching import (
    RULES, SwitchConfig, SwitchEvent, SwitchingState, commanded_centroid_velocity, landmark_distances,
    subsystem_by_distance,
)

__all__ = [
    "ControlOutput", "ControlParams", "FORMS", "Noise", "RULES", "SwitchConfig", "SwitchEvent",
    "SwitchingState", "attraction_to_centroid", "centroid", "commanded_centroid_velocity",
    "evaluate", "gradient_reference", "kappa", "landmark_attraction", "landmark_distances",
    "lyapunov", "lyapunov_all", "obstacle_avoidance", "pair_avoidance", "phi_max_paper",
    "steering_angle_needed", "steering_laws", "subsystem_by_distance", "target_attraction",
    "turn_rate_bound",
]
