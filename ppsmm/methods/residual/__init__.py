"""The Residual baseline: the method (`method`), its networks, loss and policy (`policy`), and the base's cached
chunks it corrects (`base_chunks`)."""
from ppsmm.methods.residual.method import Residual  # noqa: F401  (registration)
