"""The vehicle's mind: flowfield estimation and formation steering.

Pure numpy functions (no I/O, clock, logging or networking) implementing
Peterson and Paley, "Distributed Estimation for Motion Coordination in an
Unknown Spatially Varying Flowfield" (AIAA JGCD engineering note), as written
out in ``docs/method.md``.
"""

__version__ = "0.2.1"
