# The one image of the recipes (compose, Kubernetes): the service, the dask scheduler and workers.
#   docker build -f deploy/Dockerfile -t tessera:0.1.0 .
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/tessera
COPY pyproject.toml constraints.txt README.md ./
COPY pipeline pipeline
COPY workers workers
COPY api api
COPY stitching stitching
RUN pip install --no-cache-dir -c constraints.txt '.[slurm,kubernetes]' \
    && python -m compileall -q pipeline workers api stitching
COPY deploy/dask.yaml /etc/dask/dask.yaml
ENV DASK_CONFIG=/etc/dask OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
EXPOSE 8000 8786 8787
CMD ["tessera", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
