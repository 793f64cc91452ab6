"""Rerun recordings of trials and sessions, and opening them in rerun's viewer."""

from gaptrack.viz.recording import (
    finite_difference_kinematics,
    write_recording,
    write_session_recording,
)
from gaptrack.viz.view import find_recordings, view, viewer_command

__all__ = [
    "find_recordings",
    "finite_difference_kinematics",
    "view",
    "viewer_command",
    "write_recording",
    "write_session_recording",
]
