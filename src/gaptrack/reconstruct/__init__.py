"""Stage 3: 3-D tag poses from calibrated cameras (triangulation, 6-DoF refinement)."""

from gaptrack.reconstruct.pose import Sighting, TagPose, estimate_pose, estimate_tag_pose
from gaptrack.reconstruct.triangulate import triangulate

__all__ = ["Sighting", "TagPose", "estimate_pose", "estimate_tag_pose", "triangulate"]
