# Capture-client host: one client per camera pair (RELIEF_PAIR), talking to the server
# at RELIEF_SERVER. Settings come from the host's env file:
#   docker compose --env-file deploy/env/client-front.env -f deploy/compose/client.yml up -d
# Host networking (no NAT between the cameras' host and the studio network), the camera
# devices named in the env file, and USB. An unused RELIEF_DEVICE_n maps /dev/null to a
# dummy name, so one file serves V4L2, DV and IIDC hosts.
name: relief-client

services:
  client:
    build:
      context: ../..
      dockerfile: deploy/compose/Dockerfile
    image: ${RELIEF_IMAGE:-relief:latest}
    command: ["client", "--scene", "/etc/relief/scene.toml",
              "--pair", "${RELIEF_PAIR:?set RELIEF_PAIR (front, right, back, left, top) in the env file}",
              "--server", "${RELIEF_SERVER:?set RELIEF_SERVER (tcp://HOST:5555) in the env file}"]
    network_mode: host
    restart: unless-stopped
    init: true
    stop_signal: SIGINT
    stop_grace_period: 10s
    devices:
      - ${RELIEF_DEVICE_1:-/dev/null}:${RELIEF_DEVICE_1:-/dev/relief-unused-1}
      - ${RELIEF_DEVICE_2:-/dev/null}:${RELIEF_DEVICE_2:-/dev/relief-unused-2}
      - ${RELIEF_DEVICE_3:-/dev/null}:${RELIEF_DEVICE_3:-/dev/relief-unused-3}
      - ${RELIEF_DEVICE_4:-/dev/null}:${RELIEF_DEVICE_4:-/dev/relief-unused-4}
      - /dev/bus/usb:/dev/bus/usb
    group_add:
      - "${VIDEO_GID:-44}"
      - "${PLUGDEV_GID:-46}"
    volumes:
      - /etc/relief:/etc/relief:ro
      - /var/lib/relief:/var/lib/relief
      # udev database: lets libusb / libdc1394 enumerate cameras by serial
      - /run/udev:/run/udev:ro
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    logging:
      driver: journald
