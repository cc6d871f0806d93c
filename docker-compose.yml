# The ECU and the plant simulator as two containers on the HOST's vcan0.
#
#   sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0   # or systemd/vcan0.netdev
#   docker compose up --build
#
# network_mode: host is what makes SocketCAN work: a CAN interface lives in a
# network namespace, and the host's vcan0 is only visible from the host's.
# Real-time for the ECU: SCHED_FIFO needs CAP_SYS_NICE (or an rtprio ulimit)
# and, on cgroup v1 hosts with RT group scheduling, an RT runtime budget
# (`cpu_rt_runtime`); cgroup v2 hosts normally need nothing more.
# Same choices as the systemd units in systemd/ (see systemd/README.md).
# SecOC keys (docs/can.md, "Keys"): compose secrets from the host's /etc/turbojet (override with
# TURBOJET_SECOC_KEY / TURBOJET_DRILL_KEY), mounted at /run/secrets/ and named to the processes
# by TURBOJET_KEY_FILE / TURBOJET_DRILL_KEY_FILE; the ECU gets no drill key.

x-turbojet: &turbojet
  build:
    context: .
    dockerfile: docker/Dockerfile
  image: turbojet:latest
  network_mode: host
  restart: on-failure
  environment:
    PYTHONUNBUFFERED: "1"

services:
  plant:
    <<: *turbojet
    command: ["python", "-m", "plant_sim", "--bus", "socketcan:vcan0", "--mode", "realtime",
              "--scenario", "nominal", "--drills", "--duration", "0"]
    # Off the ECU's core.
    cpuset: "0"
    secrets: [turbojet-secoc.key, turbojet-drill.key]
    environment:
      PYTHONUNBUFFERED: "1"
      OPENBLAS_NUM_THREADS: "1"  # small matrices: a BLAS thread pool only adds wake-ups
      TURBOJET_KEY_FILE: /run/secrets/turbojet-secoc.key
      TURBOJET_DRILL_KEY_FILE: /run/secrets/turbojet-drill.key

  ecu:
    <<: *turbojet
    # No depends_on: plant -- the ECU must start and run without the plant.
    command: ["python", "-m", "ecu", "--bus", "socketcan:vcan0", "--mode", "realtime",
              "--config", "/etc/turbojet/ecu.toml"]
    cap_add: [SYS_NICE]
    cpuset: "1"
    secrets: [turbojet-secoc.key]
    environment:
      PYTHONUNBUFFERED: "1"
      OPENBLAS_NUM_THREADS: "1"  # small matrices: a BLAS thread pool only adds wake-ups
      TURBOJET_KEY_FILE: /run/secrets/turbojet-secoc.key
    ulimits:
      rtprio: 49        # SCHED_FIFO up to 49, just below PREEMPT_RT's IRQ threads (50)
      memlock: -1       # lets the ECU mlockall()
    volumes:
      - type: bind
        source: ${TURBOJET_ECU_CONFIG:-/etc/turbojet/ecu.toml}
        target: /etc/turbojet/ecu.toml
        read_only: true   # long syntax: a missing source is an error, not a new empty dir

secrets:
  turbojet-secoc.key:
    file: ${TURBOJET_SECOC_KEY:-/etc/turbojet/secoc.key}
  turbojet-drill.key:
    file: ${TURBOJET_DRILL_KEY:-/etc/turbojet/drill.key}
