# Sourced by the experiment scripts: start_envserver starts a private envserver on a free
# loopback port and sets ENDPOINT and ENVSERVER_PID; stop_envserver stops that one process.
ROOT=$(git -C "$(dirname "${BASH_SOURCE[0]}")" rev-parse --show-toplevel)
start_envserver() {
    local log
    log=$(mktemp /tmp/rewire-envserver.XXXXXX)
    "$ROOT/.venv/bin/python" -m rewire_envserver --port 0 > "$log" 2>&1 &
    ENVSERVER_PID=$!
    for _ in $(seq 100); do
        if grep -q "listening on" "$log"; then break; fi
        sleep 0.1
    done
    ENDPOINT="http://$(grep -o 'listening on [^ ]*' "$log" | awk '{print $3}')"
    echo "envserver pid $ENVSERVER_PID at $ENDPOINT" >&2
}
stop_envserver() {
    kill "$ENVSERVER_PID" 2>/dev/null
    wait "$ENVSERVER_PID" 2>/dev/null
}
