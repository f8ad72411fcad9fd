"""tacflight: tactical exploration guidance for multi-rotor UAVs.

The numerical core (``mapping``, ``exploration``, ``planning``, ``trajectory``) imports numpy,
scipy and osqp only; ``service`` is the asyncio daemon around it. The simulator lives in the
separate package ``sitl``, which imports tacflight and never the other way round.
"""

__version__ = "0.1.0"
