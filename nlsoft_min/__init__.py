"""nlsoft-min: pure-NumPy reference implementation of "High-bandwidth nonlinear control
for soft actuators with recursive network models" (Aguasvivas Manzano et al.).

The modules follow the steps of the method: ``plant`` (the simulated actuator),
``excitation`` and ``data`` (Step 1), ``layers``, ``model`` and ``train`` (Step 2).
"""

from nlsoft_min.model import RecursiveModel, load_model, save_model
from nlsoft_min.plant import Observation, PlantParams, SoftActuator

__all__ = ["RecursiveModel", "load_model", "save_model", "Observation", "PlantParams",
           "SoftActuator"]
