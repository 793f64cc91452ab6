"""Stage 4: rigid body models (tags, CoM, head) and body poses in the track frame."""

from gaptrack.body.model import RigidBody, load_body

__all__ = ["RigidBody", "load_body"]
