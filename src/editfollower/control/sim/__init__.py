"""Closed-loop simulation of :class:`~editfollower.control.follower.Follower` controllers: lead profiles
(:mod:`editfollower.control.sim.profiles`), batched followers and platoons (:mod:`editfollower.control.sim.simulate`)
and what
the ``simulate`` verb writes (:mod:`editfollower.control.sim.simulate_output`).

The simulation function itself is ``editfollower.control.sim.simulate.simulate``; it is not re-exported here, where its
name would hide the module of the same name.
"""

from editfollower.control.sim.profiles import PROFILES, LeadProfile, make_profile, parse_lead
from editfollower.control.sim.simulate import SimResult, amplification, string_stability
from editfollower.control.sim.simulate_output import simulate_command

__all__ = [
    "PROFILES",
    "LeadProfile",
    "SimResult",
    "amplification",
    "make_profile",
    "parse_lead",
    "simulate_command",
    "string_stability",
]
