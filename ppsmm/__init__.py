"""ppsmm: cross-modality Proxy Policy Steering.

The core imports torch and numpy only; concrete encoders live in `encoders/`, MuJoCo tasks in `tasks/`.
"""
from ppsmm.encoder import SensorEncoder
from ppsmm.registry import BASES, ENCODERS, METHODS, SUITES, TASKS, Registry, RegistryError
from ppsmm.specs import ActionSpec, FlowSchedule, SensorSpec, SpecError, check_compatible

__all__ = [
    "ActionSpec", "BASES", "ENCODERS", "FlowSchedule", "METHODS", "Registry", "RegistryError", "SensorEncoder",
    "SensorSpec", "SpecError", "SUITES", "TASKS", "check_compatible",
]
__version__ = "0.1.0"
