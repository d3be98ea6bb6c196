# The live view of `mrrctl up --view` (services/compose.py format, started after deploy/compose.yaml's
# services): a Foxglove WebSocket server on VIEW_PORT following the stack's robot (ROBOT).
services:
  view:
    command: ["${PYTHON}", "-m", "services.view", "--robot", "${ROBOT}", "--port", "${VIEW_PORT:-8765}"]
    environment:
      PYTHONUNBUFFERED: "1"
    ready:
      log: "mrrctl view: serving ws://"
      timeout_s: 60
    stop_signal: SIGINT
