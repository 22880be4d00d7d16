"""Live: the one incremental estimator fed as messages arrive, streamed to a sink."""

from wsr_gtsam.live.runner import *  # noqa: F403 - the package's public names
