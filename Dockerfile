# The server image: assetbridge[server,cli] (no torch), run as an unprivileged user.
#
# The build context is the whole repository less .dockerignore, and the first stage builds the
# same wheel `pip install .` would: whatever pyproject declares is in the context, so the two
# cannot drift apart (tests/test_image.py builds this Python layer the way this file says).
FROM python:3.11-slim AS build
WORKDIR /src
COPY . .
RUN pip wheel --no-cache-dir --disable-pip-version-check --no-deps --wheel-dir /wheels .

FROM python:3.11-slim
RUN useradd --system --uid 10001 --home-dir /home/assetbridge --create-home assetbridge
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir --disable-pip-version-check --root-user-action=ignore \
      "$(ls /wheels/assetbridge-*.whl)[server,cli]" \
 && rm -rf /wheels
USER assetbridge
WORKDIR /home/assetbridge
# Every serve setting also comes from ASSETBRIDGE_* variables (docs/deployment.md); the image listens
# on all interfaces. Secrets: ASSETBRIDGE_ADMIN_KEY_FILE and ASSETBRIDGE_DATABASE_URL_FILE.
ENV ASSETBRIDGE_HOST=0.0.0.0 \
    ASSETBRIDGE_PORT=8000 \
    PYTHONUNBUFFERED=1
EXPOSE 8000
# Healthy = the server answers and so does its database (/readyz); no curl in a slim image.
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('ASSETBRIDGE_PORT', '8000'), timeout=4)"]
CMD ["assetbridge", "serve"]
