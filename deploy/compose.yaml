# docker compose -f deploy/compose.yaml up --build
services:
  vinn:
    build: ..
    image: vinn:latest
    ports: ["50051:50051", "8000:8000"]
    environment:
      VINN_MAX_SESSIONS: "400"
      VINN_DRAIN_GRACE_S: "20"
    stop_grace_period: 60s
    restart: unless-stopped
