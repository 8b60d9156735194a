"""Camera calibration commands (issue 5): ``mlmd calibrate intrinsics`` from chessboard
photos and ``mlmd calibrate extrinsics`` from a chessboard or ArUco markers lying on the
table at known base-frame positions. Each writes its result and its reprojection error
into the cell config. OpenCV is imported only when a command runs.
"""

from __future__ import annotations

from mlmd import hookimpl


def _lazy(name: str):
    def call(*args):
        from mlmd_plugins.calibration import commands

        return getattr(commands, name)(*args)

    return call


@hookimpl
def register_commands(register):
    register(
        ("calibrate", "intrinsics"),
        "camera intrinsics and distortion from chessboard photos, into the cell config",
        _lazy("setup_intrinsics"),
        _lazy("run_intrinsics"),
    )
    register(
        ("calibrate", "extrinsics"),
        "the camera's pose in the robot base frame from a chessboard or ArUco markers on the table",
        _lazy("setup_extrinsics"),
        _lazy("run_extrinsics"),
    )
