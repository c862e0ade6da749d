# The server image: core + schemas + server, no torch.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY core core
COPY schemas schemas
COPY server server
COPY client client
COPY migrations migrations
RUN pip install --no-cache-dir ".[server]"
EXPOSE 8000
CMD ["assetbridge", "serve", "--host", "0.0.0.0", "--port", "8000"]
