"""Stage 4: rigid body models (tags, CoM, head) and body poses in the track frame."""

from gaptrack.body.model import BodyTag, RigidBody, load_body

__all__ = ["BodyTag", "RigidBody", "load_body"]
