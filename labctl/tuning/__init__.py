"""``labctl tune``: the ADRC gains searched on the simulator, over several seeds, certified first.

:mod:`labctl.tuning.space` maps optimiser parameters to candidate profiles, :mod:`.evaluate`
scores one simulated run, :mod:`.objective` turns seed-averaged runs into one number,
:mod:`.search` drives the optimiser (optuna's TPE sampler, the optional extra ``labctl[tune]``)
with the seeds simulated in parallel, :mod:`.report` checks the result on unseen seeds and writes the
tuned profile.
"""

from __future__ import annotations

from labctl.extras import Requirement

OPTUNA = Requirement("optuna", extra="tune")
"""The optimiser behind ``labctl tune`` (TPE over the continuous gains and the integer m)."""
