# docker compose up: PostgreSQL, then migrations, then the API and the workers (one image).
# Writes need `Authorization: Bearer $SPARSESHAPE_API_KEYS`. There is no default key: without one in the
# environment or in .env next to this file, compose refuses to start (a well-known default would let anyone write).
x-environment: &environment
  SPARSESHAPE_DATABASE_URL: postgresql+psycopg://sparseshape:sparseshape@postgres:5432/sparseshape
  SPARSESHAPE_DATA_DIR: /data
  SPARSESHAPE_API_KEYS: "${SPARSESHAPE_API_KEYS:?set SPARSESHAPE_API_KEYS to your write key, in the environment or in .env}"

x-service: &service
  build: .
  image: sparseshape:latest
  environment: *environment
  volumes:
    - blobs:/data
  restart: unless-stopped

# `docker compose --profile ray up`: sharded scoring on a Ray cluster (README "Scaling out"). One image with Ray for
# the head, the worker and the API, which joins the cluster as a node without CPUs and scores on the shard actors.
x-ray-service: &ray-service
  <<: *service
  build:
    context: .
    args:
      EXTRAS: "[ray]"
  image: sparseshape:ray
  profiles: ["ray"]
  shm_size: "2gb"  # Ray's object store lives in /dev/shm (64 MB by default in a container)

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

  ray-head:
    <<: *ray-service
    command: ["ray", "start", "--head", "--port=6379", "--include-dashboard=false", "--block"]
    healthcheck: &ray-health
      test: ["CMD", "ray", "health-check", "--address=ray-head:6379"]
      interval: 10s
      timeout: 5s
      retries: 5

  ray-worker:  # one more host: `ray start --address=<head>:6379 --block` there, with this image
    <<: *ray-service
    command: ["ray", "start", "--address=ray-head:6379", "--block"]
    healthcheck: *ray-health
    depends_on:
      - ray-head

  api-ray:  # the API on port 8001, its queries scored by SPARSESHAPE_RAY_SHARDS actors on the cluster
    <<: *ray-service
    environment:
      <<: *environment
      SPARSESHAPE_SCORING: ray
      SPARSESHAPE_RAY_ADDRESS: auto
      SPARSESHAPE_RAY_SHARDS: "2"
    command: ["sh", "-c", "ray start --address=ray-head:6379 --num-cpus=0 && exec sparseshape serve --host 0.0.0.0 --port 8000 --workers 0"]
    ports:
      - "8001:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=5).status != 200)"]
      interval: 10s
      timeout: 10s
      retries: 5
    depends_on:
      migrate:
        condition: service_completed_successfully
      ray-head:
        condition: service_healthy

volumes:
  pgdata:
  blobs:
