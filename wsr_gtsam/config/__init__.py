"""The one typed configuration (moved; see schema.py)."""

from wsr_gtsam.config.schema import *  # noqa: F403
