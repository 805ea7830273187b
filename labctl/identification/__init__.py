"""Plant identification from a recorded run: motor lag, command delay, wheel-speed scale, noise
and slip of labctl.sim.plant's model, with confidence intervals. Pure numpy on arrays."""

from labctl.identification.estimate import Estimate, Identification, identify
from labctl.identification.fit import IdentificationError, RunData, prepare
from labctl.identification.model import Wheels

__all__ = ["Estimate", "Identification", "IdentificationError", "RunData", "Wheels", "identify", "prepare"]
