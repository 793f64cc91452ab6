"""Stage 3: 3-D tag poses from calibrated cameras (triangulation, 6-DoF refinement)."""

from gaptrack.reconstruct.pose import TagPose, estimate_tag_pose
from gaptrack.reconstruct.triangulate import triangulate

__all__ = ["TagPose", "estimate_tag_pose", "triangulate"]
