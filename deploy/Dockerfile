# One image for every SPARC Stream role (router, edge, server, sim): the CPU build.
#   docker build -f deploy/Dockerfile -t sparc-stream .
# For a GPU server, start from an image with CUDA and install the matching torch
# wheel before `scripts/setup` (it keeps an installed torch).
FROM python:3.11-slim
WORKDIR /opt/sparc-stream
COPY . .
RUN scripts/setup && rm -rf /root/.cache/pip
ENV PATH=/opt/sparc-stream/.venv/bin:$PATH \
    MUJOCO_GL=egl \
    PYTHONUNBUFFERED=1
# SIGTERM is every daemon's clean shutdown.
STOPSIGNAL SIGTERM
ENTRYPOINT ["sparc"]
