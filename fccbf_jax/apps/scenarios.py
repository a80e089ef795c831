"""The paper's scenarios: moved to :mod:`fccbf_jax.scenarios` (the library's presets); this name stays."""

from ..scenarios import *  # noqa: F401,F403
from ..scenarios import __all__  # noqa: F401
from ..scenarios import TOOL_DOWN  # noqa: F401
