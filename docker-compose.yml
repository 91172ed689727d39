# Dual-AEB on one edge box: the rule service, the MLLM service and the gateway.
#
#   docker compose up -d                        # CPU: rule 8101, MLLM 8102, gateway 8100
#   docker compose --profile jetson up -d rule mllm-jetson gateway     # on a Jetson (Orin)
#
# Three MLLM replicas (mllm, mllm-2, mllm-3; host ports 8102-8104), the gateway calling each
# by name and sending each call to the least-loaded healthy one (docs/gateway.md):
#   DUAL_AEB_GATEWAY_MLLM_URLS=http://mllm:8102,http://mllm-2:8102,http://mllm-3:8102 \
#     docker compose --profile replicas up -d
# (`--scale mllm=N` is not the way: the replicas would share one host port, and the gateway
# would see one name behind Docker's DNS round robin, not each replica's load and health.)
# The rule service's worker processes: DUAL_AEB_RULE_WORKERS (default 1).
#
# Configuration is by environment: DUAL_AEB_RULE_*, DUAL_AEB_MLLM_*, DUAL_AEB_GATEWAY_*
# (every settings field of each service; see docs/gateway.md for the gateway's).
# Published ports bind to ${DUAL_AEB_BIND:-127.0.0.1}; set DUAL_AEB_BIND=0.0.0.0 to serve
# the AD stack on another host. The light images (rule, gateway) carry no torch.
#
# Access: inside its container each service binds 0.0.0.0, reachable only through the
# compose network and its published port, so the services start without tokens
# (*_CONNECTIONS__ALLOW_UNAUTHENTICATED_BIND). Before publishing off loopback
# (DUAL_AEB_BIND=0.0.0.0) give the gateway tokens: `dual-aeb token new ad-stack
# --tokens-file secrets/tokens`, mount it, and set DUAL_AEB_GATEWAY_CONNECTIONS__AUTH_TOKENS_FILE.
#
# Restarts, as `dual-aeb up` does them: every service has `restart: unless-stopped`, so
# Docker restarts a container that exits (with its own growing delay) until it is stopped
# by hand. Each stands alone: the gateway waits at its first start for a healthy rule
# service, never for the MLLM, and no dependency stops it when another dies later (it
# answers with the in-process rule and the rule decision meanwhile). Docker restarts on
# exit, not on a failing healthcheck. Every image runs as uid 10001, not root.
#
# CPU priority, as `dual-aeb up` ranks the MLLM below the quick path: every MLLM container
# has the least CPU weight, cpu_shares 2 (cgroup v2: cpu.weight 1), against the default 1024
# of the rule service and the gateway, and its threads run at SCHED_IDLE
# (DUAL_AEB_MLLM_CPU_IDLE, as `dual-aeb up --mllm-cpu-idle`). Each container is a cgroup, and
# Linux weighs cgroups before their threads: a rule-path thread waking on a CPU an MLLM
# thread holds preempts it at once only where the MLLM's cgroup weighs little enough: at
# 110 (niceness 10's weight) 0.2-4.5 % of such wakes still waited for the scheduler's next
# tick, run to run, at 2 at most 0.1 % over 2,000 wakes (`python -m bench.idle_wakeup`,
# docs/gateway.md, "CPU priorities").

x-healthcheck: &healthcheck
  interval: 10s
  timeout: 3s
  retries: 3

# one MLLM replica; `mllm` below and the named replicas of the `replicas` profile share it
x-mllm: &mllm
  build:
    context: .
    dockerfile: docker/mllm.Dockerfile
  image: dual-aeb/mllm:0.1.0
  environment:
    DUAL_AEB_MLLM_HOST: 0.0.0.0
    DUAL_AEB_MLLM_CONNECTIONS__ALLOW_UNAUTHENTICATED_BIND: "true"
    DUAL_AEB_MLLM_PORT: "8102"
    DUAL_AEB_MLLM_CACHE_DIR: /var/cache/dual-aeb
    DUAL_AEB_MLLM_CPU_IDLE: "true"
  volumes:
    - mllm-cache:/var/cache/dual-aeb
  healthcheck:
    <<: *healthcheck
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8102/readyz', timeout=2)"]
    start_period: 300s  # loading the model (where the package ships none, building one)
  restart: unless-stopped
  cpu_shares: 2

services:
  rule:
    build:
      context: .
      dockerfile: docker/rule.Dockerfile
    image: dual-aeb/rule:0.1.0
    environment:
      DUAL_AEB_RULE_HOST: 0.0.0.0
      DUAL_AEB_RULE_CONNECTIONS__ALLOW_UNAUTHENTICATED_BIND: "true"
      DUAL_AEB_RULE_PORT: "8101"
      DUAL_AEB_RULE_WORKERS: "${DUAL_AEB_RULE_WORKERS:-1}"
    ports:
      - "${DUAL_AEB_BIND:-127.0.0.1}:8101:8101"
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8101/readyz', timeout=2)"]
      start_period: 10s
    restart: unless-stopped

  mllm:
    <<: *mllm
    ports:
      - "${DUAL_AEB_BIND:-127.0.0.1}:8102:8102"

  # more replicas: each its own container and host port; they start once `mllm` is healthy,
  # so that a first start that builds the untrained tiny model into the shared cache (an
  # image without the shipped model) does it once
  mllm-2:
    <<: *mllm
    profiles: ["replicas"]
    ports:
      - "${DUAL_AEB_BIND:-127.0.0.1}:8103:8102"
    depends_on:
      mllm:
        condition: service_healthy

  mllm-3:
    <<: *mllm
    profiles: ["replicas"]
    ports:
      - "${DUAL_AEB_BIND:-127.0.0.1}:8104:8102"
    depends_on:
      mllm:
        condition: service_healthy

  mllm-jetson:
    profiles: ["jetson"]
    build:
      context: .
      dockerfile: docker/mllm-jetson.Dockerfile
    image: dual-aeb/mllm-jetson:0.1.0
    runtime: nvidia
    environment:
      DUAL_AEB_MLLM_HOST: 0.0.0.0
      DUAL_AEB_MLLM_CONNECTIONS__ALLOW_UNAUTHENTICATED_BIND: "true"
      DUAL_AEB_MLLM_PORT: "8102"
      DUAL_AEB_MLLM_CACHE_DIR: /var/cache/dual-aeb
      DUAL_AEB_MLLM_CPU_IDLE: "true"
      NVIDIA_VISIBLE_DEVICES: all
      NVIDIA_DRIVER_CAPABILITIES: compute,utility
    volumes:
      - mllm-cache:/var/cache/dual-aeb
    ports:
      - "${DUAL_AEB_BIND:-127.0.0.1}:8102:8102"
    networks:
      default:
        aliases: [mllm]  # the gateway's http://mllm:8102 reaches it when `mllm` is not started
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8102/readyz', timeout=2)"]
      start_period: 600s
    restart: unless-stopped
    cpu_shares: 2

  gateway:
    build:
      context: .
      dockerfile: docker/gateway.Dockerfile
    image: dual-aeb/gateway:0.1.0
    environment:
      DUAL_AEB_GATEWAY_HOST: 0.0.0.0
      DUAL_AEB_GATEWAY_CONNECTIONS__ALLOW_UNAUTHENTICATED_BIND: "true"
      DUAL_AEB_GATEWAY_PORT: "8100"
      DUAL_AEB_GATEWAY_RULE_URL: http://rule:8101
      # Host names clients may use: loopback (the published port) and the service's own name;
      # a port published off loopback (DUAL_AEB_BIND) needs the names its clients use added
      DUAL_AEB_GATEWAY_ALLOWED_HOSTS: "${DUAL_AEB_GATEWAY_ALLOWED_HOSTS:-127.0.0.1,localhost,::1,gateway}"
      # the MLLM replicas, comma-separated (the `replicas` profile: add mllm-2, mllm-3)
      DUAL_AEB_GATEWAY_MLLM_URLS: "${DUAL_AEB_GATEWAY_MLLM_URLS:-http://mllm:8102}"
      DUAL_AEB_GATEWAY_LOG_PATH: /var/lib/dual-aeb/decisions.jsonl
      DUAL_AEB_GATEWAY_BUDGET_MS: "${DUAL_AEB_GATEWAY_BUDGET_MS:-50}"
      # processes beside the gateway's loop that parse each request and make its rule
      # decision (as `dual-aeb up`); 0: the gateway calls the rule service for it
      DUAL_AEB_GATEWAY_PREPARE_WORKERS: "${DUAL_AEB_GATEWAY_PREPARE_WORKERS:-2}"
      # the safety floor is the gateway's own default (hard_brake_floor_s, docs/gateway.md)
      # unless set here: the image serves the trained default model
    volumes:
      - decisions:/var/lib/dual-aeb
    ports:
      - "${DUAL_AEB_BIND:-127.0.0.1}:8100:8100"
    depends_on:
      rule:
        condition: service_healthy  # the MLLM is not waited for: the gateway answers without it
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8100/readyz', timeout=2)"]
      start_period: 10s
    restart: unless-stopped

volumes:
  mllm-cache:
  decisions:
