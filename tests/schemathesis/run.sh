#!/usr/bin/env bash
# API fuzzing: schemathesis generates requests from api/openapi.yaml and checks every answer of a
# live `hemirad serve` against the same document (status codes, content types, headers, schemas,
# no 5xx). Not part of `cargo test`: it needs Python and PyPI and runs for a few minutes.
#
#   tests/schemathesis/run.sh                 # all phases, 100 examples per operation
#   EXAMPLES=500 tests/schemathesis/run.sh    # more
#   HEMIRAD=target/debug/hemirad tests/schemathesis/run.sh   # another binary (skips the build)
#   SEED=1234 tests/schemathesis/run.sh       # replay a run (each run prints its seed at the end)
#
# Schemathesis goes into a virtualenv under /tmp (VENV); reports (JUnit XML, NDJSON events) go to
# REPORTS. The exit status is schemathesis's: 0 when no check failed.
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/../.." && pwd)
VENV=${VENV:-/tmp/hemirad-schemathesis-venv}
PORT=${PORT:-18480}
EXAMPLES=${EXAMPLES:-100}
# A fresh seed each run unless one is given: with a fixed one (20261212) the stateful phase
# followed none of the submission's links, run after run.
SEED=${SEED:-}
REPORTS=${REPORTS:-/tmp/hemirad-schemathesis-report}
SCHEMATHESIS_VERSION=${SCHEMATHESIS_VERSION:-4.32.5}

if [ ! -x "$VENV/bin/schemathesis" ]; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "schemathesis==$SCHEMATHESIS_VERSION"
fi

if [ -z "${HEMIRAD:-}" ]; then
    (cd "$ROOT" && cargo build --release --quiet --bin hemirad)
    HEMIRAD="$ROOT/target/release/hemirad"
fi

DATA=$(mktemp -d /tmp/hemirad-schemathesis-data.XXXXXX)
LOG="$REPORTS/server.log"
mkdir -p "$REPORTS"
# Small caps and short solves, so generated jobs finish quickly; a queue deep enough that the jobs
# the examples and the stateful phase create never meet the (documented) 503 of a full one; a data
# dir, so the durable paths are fuzzed too.
"$HEMIRAD" serve --listen "127.0.0.1:$PORT" --data-dir "$DATA" --workers 1 --queue 64 --max-jobs 1024 \
    --max-solve-time 2s --max-elements 5000 --max-image 512 --max-hemicube 128 --retention 10m \
    >"$LOG" 2>&1 &
SERVER=$!
cleanup() {
    kill "$SERVER" 2>/dev/null || true
    wait "$SERVER" 2>/dev/null || true
    rm -rf "$DATA"
}
trap cleanup EXIT
for _ in $(seq 100); do
    curl -sf "http://127.0.0.1:$PORT/healthz" >/dev/null 2>&1 && break
    sleep 0.1
done

# A finished job, so operations on {id} also meet a real one (the spec's example id).
curl -sf -X POST "http://127.0.0.1:$PORT/v1/jobs?elements=500&hemicube=32&width=32&height=24" \
    -H 'Content-Type: model/gltf+json' --data-binary @"$ROOT/scenes/cornell.gltf" >/dev/null

status=0
"$VENV/bin/schemathesis" --config-file "${CONFIG:-$ROOT/tests/schemathesis/schemathesis.toml}" run "$ROOT/api/openapi.yaml" \
    --url "http://127.0.0.1:$PORT" \
    --checks all \
    --max-examples "$EXAMPLES" \
    ${SEED:+--seed "$SEED"} \
    --workers 1 \
    --request-timeout 30 \
    --suppress-health-check too_slow,filter_too_much \
    --report junit,ndjson --report-dir "$REPORTS" \
    "$@" || status=$?
echo "server log: $LOG; reports: $REPORTS"
if grep -q "panicked" "$LOG"; then
    echo "the server log records a panic" >&2
    status=1
fi
exit $status
