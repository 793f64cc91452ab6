"""Stage 5: kinematics, initial conditions at the gap, trial classification."""

from gaptrack.kinematics.classify import ClassifyOptions, classify_trial
from gaptrack.kinematics.series import InitialConditions, initial_conditions, kinematics

__all__ = ["ClassifyOptions", "InitialConditions", "classify_trial", "initial_conditions",
           "kinematics"]
