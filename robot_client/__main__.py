"""``python -m robot_client``."""

from shared.placeholder import not_yet

not_yet("robot daemon", "capture, vision and streaming issues")
