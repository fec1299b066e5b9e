# One image for every process of nbv-grasp; the command picks the service:
#   docker run --rm nbv-grasp router --config /etc/nbv/router.json5
#   docker run --rm nbv-grasp serve scanner --connect tcp/ROUTER_HOST:7447 --object block
# Build from the repository root:  docker build -f docker/Dockerfile -t nbv-grasp .
FROM python:3.11-slim-bookworm

# The shared libraries open3d links against (the same list as scripts/setup.sh).
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libgl1 libegl1 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/nbv
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
COPY examples ./examples
RUN pip install --no-cache-dir .

COPY docker/router.json5 /etc/nbv/router.json5
# Recordings (nbv serve recorder --out-dir /runs); mount a host folder here.
VOLUME ["/runs"]
ENV PYTHONUNBUFFERED=1
# One compute thread per service process, as `nbv up` gives its children (supervisor.threads):
# idle OpenMP/BLAS threads spin on the cores the other services of the host need
# (docs/deploy.md, "Transport cost"); scale a service with more workers instead.
ENV OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1

ENTRYPOINT ["nbv"]
CMD ["--help"]
