"""The Specialist baseline."""
from ppsmm.methods.specialist.method import Specialist  # noqa: F401  (registration)
