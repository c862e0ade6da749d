# assetbridge with PostgreSQL: `docker compose up`.
# db: PostgreSQL with a health check; migrate: one-shot `assetbridge db upgrade`
# once the database is healthy; server: starts after the migration succeeded.
services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: assetbridge
      POSTGRES_PASSWORD: assetbridge
      POSTGRES_DB: assetbridge
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U assetbridge -d assetbridge"]
      interval: 5s
      timeout: 3s
      retries: 20

  migrate:
    build: .
    command: ["assetbridge", "db", "upgrade"]
    environment:
      ASSETBRIDGE_DATABASE_URL: postgresql+psycopg://assetbridge:assetbridge@db:5432/assetbridge
    depends_on:
      db:
        condition: service_healthy
    restart: "no"

  server:
    build: .
    command: ["assetbridge", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "2"]
    environment:
      ASSETBRIDGE_DATABASE_URL: postgresql+psycopg://assetbridge:assetbridge@db:5432/assetbridge
      ASSETBRIDGE_ADMIN_KEY: ${ASSETBRIDGE_ADMIN_KEY:?set ASSETBRIDGE_ADMIN_KEY to the first admin key}
    ports:
      - "8000:8000"
    healthcheck:  # ready = the server answers and so does its database
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 3
    depends_on:
      migrate:
        condition: service_completed_successfully

volumes:
  pgdata:
