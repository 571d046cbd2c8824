# One image for the api, worker and migrate services (see docker-compose.yml).
# The benchmark meshes under ../shared/data are research-only: they are never copied into this image.
# The page's three.js is committed under app/web/static/vendor/, so the image needs no Node.js stage.

FROM python:3.11-slim
# No image-wide thread pins: workers and the API's query children pin their own pools to one thread
# (app/runtime.py), and the API process scores queries on all of numba's threads. Under a CPU quota, cap
# that with NUMBA_NUM_THREADS on the api service.
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    SPARSESHAPE_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/tmp/numba
WORKDIR /app
COPY pyproject.toml README.md* ./
COPY sparseshape ./sparseshape
COPY sparseshape_client ./sparseshape_client
COPY app ./app
COPY workers ./workers
COPY migrations ./migrations
COPY bench ./bench
# EXTRAS="[ray]": the image of docker-compose.yml's `ray` profile (sharded scoring); the default image has no Ray
ARG EXTRAS=""
RUN rm -rf app/web/node_modules \
 && pip install ".${EXTRAS}" \
 && useradd --create-home --uid 10001 sparseshape \
 && mkdir -p /data \
 && chown sparseshape /data
USER sparseshape
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --retries=5 \
  CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status != 200)"
# the API alone; workers run as their own service (`sparseshape worker`)
CMD ["sparseshape", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
