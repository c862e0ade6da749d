"""The package's version, written once: pyproject reads it from here (`[tool.setuptools.dynamic]`),
the server puts it in /healthz and the OpenAPI document, and `assetbridge --version` prints it.
It lives in schemas, the layer every side installs, so the torch-free client has it too."""

__version__ = "0.2.0"
