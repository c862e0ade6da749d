"""Where tests keep what outlives a checkout (built environments, mypy's cache): the user's cache folder,
so a fresh clone (CI) starts from the last run's work."""

from __future__ import annotations

import os
from pathlib import Path

USER_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "assetbridge"
