# One host (a big workstation): the service, a dask scheduler and workers, PostgreSQL and an S3
# endpoint (MinIO), each its own container.   docker compose -f deploy/compose.yaml up -d --scale worker=4
# Edit the x-secrets values first. The service is then http://localhost:8000/api/v1 .
x-secrets: &secrets
  TESSERA_ADMIN_KEY: change-me-admin-key
  AWS_ACCESS_KEY_ID: tessera
  AWS_SECRET_ACCESS_KEY: change-me-s3-secret
x-image: &image
  image: tessera:0.1.0
  build: {context: .., dockerfile: deploy/Dockerfile}

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: tessera
      POSTGRES_PASSWORD: change-me-postgres
      POSTGRES_DB: tessera
    volumes: [postgres:/var/lib/postgresql/data]
    healthcheck:
      test: [CMD, pg_isready, -U, tessera, -d, tessera]
      interval: 5s
  s3:
    image: minio/minio:latest
    command: [server, /data]
    environment:
      MINIO_ROOT_USER: tessera
      MINIO_ROOT_PASSWORD: change-me-s3-secret
    volumes: [s3:/data]
  s3-bucket:   # makes the bucket once
    image: minio/mc:latest
    depends_on: [s3]
    entrypoint: [sh, -c, "until mc alias set s3 http://s3:9000 tessera change-me-s3-secret; do sleep 1; done; mc mb -p s3/tessera"]
  scheduler:
    <<: *image
    command: [dask, scheduler, --host, 0.0.0.0, --port, "8786", --dashboard-address, ":8787"]
    restart: unless-stopped
    ports: ["127.0.0.1:8787:8787"]
  worker:     # one process, one thread each: scale with --scale worker=N (N = cores)
    <<: *image
    command: [dask, worker, "tcp://scheduler:8786", --nthreads, "1", --memory-limit, 6GiB, --local-directory, /scratch]
    environment: *secrets
    restart: unless-stopped   # a worker ends when its scheduler goes away; it comes back with it
    depends_on: [scheduler]
    volumes: [scratch:/scratch]
  tessera:
    <<: *image
    command: [tessera, serve, --host, 0.0.0.0, --port, "8000", --data-dir, /data]
    environment:
      <<: *secrets
      TESSERA_CLUSTER: tcp://scheduler:8786
      TESSERA_DATABASE_URL: postgresql+psycopg2://tessera:change-me-postgres@postgres:5432/tessera
      TESSERA_STORAGE_URL: s3://tessera/data
      TESSERA_S3_ENDPOINT_URL: http://s3:9000
      TESSERA_SCRATCH_DIR: /scratch
    ports: ["127.0.0.1:8000:8000"]
    depends_on:
      postgres: {condition: service_healthy}
      scheduler: {condition: service_started}
      s3-bucket: {condition: service_completed_successfully}
    volumes: [data:/data, scratch:/scratch]

volumes:
  postgres: {}
  s3: {}
  data: {}
  scratch: {}
