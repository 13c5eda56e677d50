# Render host: the server binds tcp://0.0.0.0:5555 (frames) and the scene's trigger
# port; every client connects to it. Settings come from the host's env file:
#   docker compose --env-file deploy/env/server.env -f deploy/compose/server.yml up -d
# Host networking, the GPU (DRI render nodes), USB and input devices for the steering
# wheel, and the X11 socket for the window (set DISPLAY; or run headless, see README).
name: relief-server

services:
  server:
    build:
      context: ../..
      dockerfile: deploy/compose/Dockerfile
    image: ${RELIEF_IMAGE:-relief:latest}
    command: ["server", "--scene", "/etc/relief/scene.toml", "--bind", "tcp://0.0.0.0:5555"]
    network_mode: host
    restart: unless-stopped
    init: true
    stop_signal: SIGINT
    stop_grace_period: 15s
    devices:
      - /dev/dri:/dev/dri
      - /dev/bus/usb:/dev/bus/usb
      - /dev/input:/dev/input
    group_add:
      - "${VIDEO_GID:-44}"
      - "${RENDER_GID:-105}"
      - "${INPUT_GID:-104}"
      - "${PLUGDEV_GID:-46}"
    environment:
      DISPLAY: ${DISPLAY:-:0}
      XAUTHORITY: /tmp/.Xauthority
    volumes:
      - /etc/relief:/etc/relief:ro
      - /var/lib/relief:/var/lib/relief
      - /run/udev:/run/udev:ro
      - /tmp/.X11-unix:/tmp/.X11-unix:ro
      - ${RELIEF_XAUTHORITY:-/dev/null}:/tmp/.Xauthority:ro
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    logging:
      driver: journald
    # NVIDIA GPU (needs the NVIDIA container toolkit): uncomment
    # deploy:
    #   resources:
    #     reservations:
    #       devices:
    #         - driver: nvidia
    #           count: 1
    #           capabilities: [gpu, graphics, display]
