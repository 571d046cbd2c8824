# docker compose up: PostgreSQL, then migrations, then the API and the workers (one image).
# Writes need `Authorization: Bearer $SPARSESHAPE_API_KEYS`. There is no default key: without one in the
# environment or in .env next to this file, compose refuses to start (a well-known default would let anyone write).
x-service: &service
  build: .
  image: sparseshape:latest
  environment:
    SPARSESHAPE_DATABASE_URL: postgresql+psycopg://sparseshape:sparseshape@postgres:5432/sparseshape
    SPARSESHAPE_DATA_DIR: /data
    SPARSESHAPE_API_KEYS: "${SPARSESHAPE_API_KEYS:?set SPARSESHAPE_API_KEYS to your write key, in the environment or in .env}"
  volumes:
    - blobs:/data
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: sparseshape
      POSTGRES_PASSWORD: sparseshape
      POSTGRES_DB: sparseshape
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U sparseshape -d sparseshape"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  migrate:
    <<: *service
    command: ["sparseshape", "migrate"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  api:
    <<: *service
    command: ["sparseshape", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    ports:
      - "8000:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"]
      interval: 10s
      timeout: 3s
      retries: 5

  worker:
    <<: *service
    command: ["sparseshape", "worker", "--concurrency", "2"]
    depends_on:
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD-SHELL", "python -c \"import sqlalchemy as sa; from app.settings import Settings; sa.create_engine(Settings().resolved_database_url).connect().close()\""]
      interval: 30s
      timeout: 10s
      retries: 3

volumes:
  pgdata:
  blobs:
