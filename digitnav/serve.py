"""Kept for the benchmark's lazy import; the helpers live in assetbridge.server.embedded."""

from assetbridge.server.embedded import free_port  # noqa: F401
