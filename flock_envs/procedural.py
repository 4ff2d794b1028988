"""Moved to :mod:`flock_envs.scenarios.procedural`; this name is the same module object."""

import sys

from .scenarios import procedural as _procedural

sys.modules[__name__] = _procedural
