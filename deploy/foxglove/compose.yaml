# The live view of `mrrctl up --view` (services/compose.py format, started after deploy/compose.yaml's
# services): a Foxglove WebSocket server on VIEW_PORT following the stack's robot (ROBOT), with its
# config_api on API_PORT (the topology's pending one and policy).
services:
  view:
    command: ["${PYTHON}", "-m", "services.view", "--robot", "${ROBOT}", "--port", "${VIEW_PORT:-8765}",
              "--api", "http://127.0.0.1:${API_PORT:-8000}"]
    environment:
      PYTHONUNBUFFERED: "1"
    ready:
      log: "mrrctl view: serving ws://"
      timeout_s: 60
    stop_signal: SIGINT
