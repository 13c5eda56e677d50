# relief image for both roles (capture client and render server).
# Build from the repository root:
#   docker build -f deploy/compose/Dockerfile -t relief:latest .
# (docker compose -f deploy/compose/<host>.yml build does the same.)
# python:3.11-slim pinned to Debian 12 (bookworm), where every package below exists
FROM python:3.11-slim-bookworm

# OpenGL through EGL (Mesa; llvmpipe where there is no GPU), ffmpeg for DV decode and
# video output, dvgrab + libraw1394/libiec61883 for DV camcorders on FireWire,
# libdc1394 for IIDC cameras, libusb for USB cameras and the steering wheel.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2 \
      ffmpeg dvgrab libdc1394-25 libraw1394-11 libiec61883-0 libusb-1.0-0 udev \
 && rm -rf /var/lib/apt/lists/*

# The account the container runs as; compose adds the host's video/render group ids.
RUN groupadd --system relief \
 && useradd --system --gid relief --home-dir /var/lib/relief --create-home relief

WORKDIR /opt/relief
COPY pyproject.toml README.md ./
COPY common ./common
COPY capture_client ./capture_client
COPY render_server ./render_server
RUN pip install --no-cache-dir . && relief --help >/dev/null

USER relief
WORKDIR /var/lib/relief
ENTRYPOINT ["relief"]
CMD ["--help"]
