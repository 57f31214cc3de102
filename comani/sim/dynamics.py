"""The version of what an action does in CoMani's simulator.

Kept apart from the simulator (no MuJoCo import), so run identity and tables can name it on a
machine without one.
"""

from __future__ import annotations

#: Bumped when the same action from the same state can lead somewhere else: the controller law
#: or its gains, substeps per control step, the robot or object models and their assets,
#: physics options, the MuJoCo version the physics is pinned to. Every run records it (written
#: once it is above 1, so records of version 1 are unchanged); a resume under another version
#: is refused and tables name runs of different versions side by side.
SIM_VERSION = "1"
#: What records without the field were played with.
LEGACY_SIM_VERSION = "1"
