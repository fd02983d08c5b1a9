"""lifelongpr: lifelong LiDAR point-cloud place recognition.

Replay sample selection (InfoQ allocation, greedy diversity, greedy forgetting), a prompt module with
two-stage training, InCloud-style distillation, the FT / InCloud / CCL / Joint baselines, three
backbones (PointNetVLAD, MinkLoc3D, PatchAugNet), real benchmark readers and a synthetic benchmark.
"""

import logging as _logging

__version__ = "0.1.0"

# a library attaches no output of its own: the application (or the CLI) decides what is shown
_logging.getLogger(__name__).addHandler(_logging.NullHandler())
