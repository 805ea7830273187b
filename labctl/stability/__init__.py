"""Loop certificates: the linearised discrete closed loop of every robot's channels, analysed (pure math).

``certify_profile(profile)`` builds, per robot and channel, controller + observer + the profile's
plant model and returns the spectral radius and gain / phase / delay margins, judged against the
profile's ``certificate`` limits. ``labctl check`` prints it; ``sim``, ``run`` and ``agent`` refuse
a profile that fails it (``--allow-uncertified`` overrides).
"""

from labctl.stability.certificate import (
    Analysis, LoopCertificate, LoopGains, ProfileCertificate, UncertifiedLoopError, analyse_loop, certify_profile,
)

__all__ = [
    "Analysis", "LoopCertificate", "LoopGains", "ProfileCertificate", "UncertifiedLoopError", "analyse_loop", "certify_profile",
]
