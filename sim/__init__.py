"""The simulated world. Its per-sub-step modules (COMPILED: the rigid body's RK4, ArduSub's pilot
input, the mixing and thrusters) are compiled with mypyc when the package is built, as
relsvc.core's are and with the same rules: the .py files are the reference, RELSVC_PURE=1 runs
them, and a compiled module whose source changed since the build is refused (setup.py,
docs/campaign.md "Speed")."""
import os

from relsvc.core import guard_compiled

COMPILED = ("vehicle", "pilot", "thrusters")

guard_compiled(__name__, os.path.dirname(os.path.abspath(__file__)))
