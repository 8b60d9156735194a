"""Object detectors: a learned anchor-free detector and a classical OpenCV one (the ODM, issue 5).

Both report classes, categories by the cell config's class table, heights from depth by
eq. (2), base-frame positions, footprints and crops (shared code in :mod:`.geometry`).
Heavy modules (OpenCV, torch) are imported inside the factories and commands so that
``mlmd --help`` stays fast.
"""

from __future__ import annotations

from mlmd import hookimpl


def _opencv(context):
    from .opencv_detector import OpenCVDetector

    return OpenCVDetector(context)


def _learned(context):
    from .learned.detector import LearnedDetector

    return LearnedDetector(context)


@hookimpl
def register_detectors(register):
    register("opencv", _opencv)
    register("learned", _learned)


@hookimpl
def register_commands(register):
    from . import commands

    commands.register_all(register)
