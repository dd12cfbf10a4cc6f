#!/usr/bin/env bash
# make compose-demo: docker/docker-compose.yml up to completion, with the images already built
# (docker/images.sh, or `docker compose build` where a registry is reachable).
#
#   docker/compose-demo.sh          # up, wait for `evaluate`, print its JSON, down (the volume stays)
#   docker/compose-demo.sh --keep   # leave the containers for inspection (tests/test_compose.py)
#
# COMPOSE_PROJECT_NAME (default: rewire, from docker/.env) names the containers, the network
# and the results volume (PROJECT_results). Exits with evaluate's status.
set -euo pipefail
cd "$(dirname "$0")"

if docker compose version >/dev/null 2>&1; then
  COMPOSE=(docker compose)
elif command -v docker-compose >/dev/null; then
  COMPOSE=(docker-compose)
else
  echo "compose-demo: neither docker compose nor docker-compose is installed" >&2
  exit 1
fi
COMPOSE+=(-f docker-compose.yml)
keep=${1:-}
start=$SECONDS

# `up -d` returns once every service has started, each after its depends_on condition
# (envserver healthy → clean-learner completed → proxy healthy → poisoned-learner completed).
if ! "${COMPOSE[@]}" up -d --no-build; then
  "${COMPOSE[@]}" logs --no-color --tail 30 >&2 || true
  exit 1
fi
evaluate=$("${COMPOSE[@]}" ps -q evaluate)
status=$(docker wait "$evaluate")
"${COMPOSE[@]}" logs --no-color evaluate
echo "compose-demo: evaluate exited $status after $((SECONDS - start)) s"
if [[ $keep != --keep ]]; then
  "${COMPOSE[@]}" down
  project=${COMPOSE_PROJECT_NAME:-rewire}
  echo "compose-demo: results in the volume ${project}_results; \`${COMPOSE[*]} down -v\` deletes it"
fi
exit "$status"
