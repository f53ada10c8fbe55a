"""The trained policy on a robot: a camera frame in, a move out (:class:`ActivePolicy`, ``occgen act``)."""

from .policy import ActivePolicy, Decision, Distance

__all__ = ["ActivePolicy", "Decision", "Distance"]
