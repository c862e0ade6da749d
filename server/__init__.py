"""The asset-library server: FastAPI app, storage, service layer, CLI (docs/architecture.md)."""

from assetbridge.schemas.version import __version__

__all__ = ["__version__"]
