# assetbridge with PostgreSQL: `docker compose up -d` after making the three secret files
# (docs/deployment.md, "With PostgreSQL in containers"):
#   mkdir -p secrets && openssl rand -hex 24 > secrets/db_password
#   echo "postgresql+psycopg://assetbridge:$(cat secrets/db_password)@db:5432/assetbridge" > secrets/database_url
#   openssl rand -hex 24 > secrets/admin_key
# db: PostgreSQL with a health check; migrate: one-shot `assetbridge db upgrade` once the database is
# healthy; server: starts after the migration succeeded, healthy once /readyz answers (the image's
# HEALTHCHECK). Secrets come in as files (/run/secrets/...), never as plain environment values.
services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: assetbridge
      POSTGRES_PASSWORD_FILE: /run/secrets/db_password
      POSTGRES_DB: assetbridge
    secrets: [db_password]
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U assetbridge -d assetbridge"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  migrate:
    build: .
    image: assetbridge:latest
    command: ["assetbridge", "db", "upgrade"]
    environment:
      ASSETBRIDGE_DATABASE_URL_FILE: /run/secrets/database_url
    secrets: [database_url]
    depends_on:
      db:
        condition: service_healthy
    restart: "no"

  server:
    build: .
    image: assetbridge:latest
    environment:
      ASSETBRIDGE_DATABASE_URL_FILE: /run/secrets/database_url
      ASSETBRIDGE_ADMIN_KEY_FILE: /run/secrets/admin_key
      ASSETBRIDGE_WORKERS: "2"                 # 2 x 2 pools x (10 + 10): within PostgreSQL's 100
      ASSETBRIDGE_METRICS_DIR: /tmp/metrics    # the workers' shared /metrics files
    secrets: [database_url, admin_key]
    ports:
      - "8000:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
    restart: unless-stopped

secrets:
  db_password:
    file: ./secrets/db_password
  database_url:
    file: ./secrets/database_url
  admin_key:
    file: ./secrets/admin_key

volumes:
  pgdata:
