#!/usr/bin/env bash
# `make docker-test`: build the image with podman, run it, wait for its health check, fetch
# /api/logs and the viewer's page, remove the container, and report the image size.
#
# These machines run no Docker engine and reach no image registry (NOTES.md "Containers"), so:
# - the base image named by the Dockerfile's FROM (python:3.11-slim-bookworm) is made locally
#   with debootstrap: Debian bookworm minbase + python3 (3.11), python3-venv, passwd and
#   ca-certificates, with a `python` -> python3 symlink. Unlike the real image, Python lives in
#   /usr/bin (Debian's 3.11.2), not /usr/local/bin; the Dockerfile only calls `python` from
#   PATH and `python -m venv`, which both provide.
# - pip cannot verify TLS inside a build here, so the dependencies' wheels are downloaded into
#   wheels/ on the host first (ignored by git) and the build installs offline from them.
# - containers run with runc (crun fails here) and explicit ulimits.
#
# Environment: IMAGE (default localhost/bpda-slam:test), DOCKER_TEST_WORK (scratch folder),
# KEEP_CONTAINER=1 to leave the container running, REBUILD_BASE=1 to remake the base image.
set -euo pipefail
cd "$(dirname "$0")/.."

IMAGE=${IMAGE:-localhost/bpda-slam:test}
NAME=${CONTAINER_NAME:-bpda-slam-docker-test}
WORK=${DOCKER_TEST_WORK:-/var/tmp/bpda-slam-docker-test}
PY=${PY:-.venv/bin/python}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
RUNTIME=(--runtime runc)
LIMITS=(--ulimit nofile=1024:1024 --ulimit nproc=1024:1024)
FROM_NAME=$(awk 'toupper($1) == "FROM" { print $2; exit }' Dockerfile)
BASE_REF="docker.io/library/${FROM_NAME}"
SUDO=""
[ "$(id -u)" = 0 ] || SUDO=sudo

log() { printf '\n==> %s\n' "$*"; }
fail() { printf '\nFAILED: %s\n' "$*" >&2; exit 1; }

# --------------------------------------------------------------------- 1. tools
missing=()
for tool in podman buildah debootstrap runc; do
  command -v "$tool" >/dev/null 2>&1 || missing+=("$tool")
done
if ((${#missing[@]})); then
  command -v apt-get >/dev/null 2>&1 || fail "missing ${missing[*]} and no apt-get to install them"
  log "installing ${missing[*]} with apt-get"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi
podman --version

# --------------------------------------------------------------------- 2. lint
log "hadolint Dockerfile"
.venv/bin/hadolint Dockerfile && echo "hadolint: clean"

# --------------------------------------------------------------------- 3. base image
mkdir -p "$WORK"
if [ "${REBUILD_BASE:-0}" = 1 ] || ! podman image exists "$BASE_REF"; then
  log "making the base image $BASE_REF with debootstrap (bookworm minbase + python3)"
  rootfs="$WORK/rootfs"
  $SUDO rm -rf "$rootfs"
  $SUDO debootstrap --variant=minbase \
    --include=python3,python3-venv,passwd,ca-certificates \
    bookworm "$rootfs" "$MIRROR" >"$WORK/debootstrap.log" 2>&1 \
    || { tail -20 "$WORK/debootstrap.log"; fail "debootstrap"; }
  $SUDO ln -sf python3 "$rootfs/usr/bin/python"
  $SUDO rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/* "$rootfs"/usr/share/doc/* \
    "$rootfs"/usr/share/man/*
  $SUDO tar -C "$rootfs" -c . | podman import \
    --change 'ENV LANG=C.UTF-8' \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["python3"]' - "$BASE_REF" >/dev/null
  $SUDO rm -rf "$rootfs"
fi
podman run --rm "${RUNTIME[@]}" "${LIMITS[@]}" "$BASE_REF" python --version

# --------------------------------------------------------------------- 4. wheels
stamp=$( (cat pyproject.toml; $PY --version) | sha256sum | cut -c1-16)
if [ "$(cat wheels/.stamp 2>/dev/null || true)" != "$stamp" ]; then
  log "downloading the dependencies' wheels into wheels/ (on the host)"
  rm -f wheels/*.whl wheels/.stamp
  $PY -m pip wheel --quiet --wheel-dir wheels . "setuptools>=68" "wheel>=0.42"
  rm -f wheels/bpda_slam-*.whl  # the image installs the package itself from the sources
  echo "$stamp" >wheels/.stamp
fi
echo "wheels/: $(ls wheels/*.whl | wc -l) wheels, $(du -sh wheels | cut -f1)"

# --------------------------------------------------------------------- 5. build
log "podman build -t $IMAGE"
t0=$(date +%s)
build=(podman build --pull=never --format docker "${RUNTIME[@]}" "${LIMITS[@]}")
# The build stage is tagged too, so that it stays the layer cache of the next run and earlier
# builds become dangling images, which are then removed (they are 1-2 GB each).
"${build[@]}" --target build -t "${IMAGE}-build-stage" .
"${build[@]}" -t "$IMAGE" .
echo "built in $(($(date +%s) - t0)) s"
podman image prune -f >/dev/null
healthcheck=$(podman image inspect --format '{{json .Config.Healthcheck}}' "$IMAGE")
[ "$healthcheck" != "null" ] || fail "the image has no HEALTHCHECK"
echo "healthcheck: $healthcheck"

# --------------------------------------------------------------------- 6. run
free_port() { $PY -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
API_PORT=$(free_port)
VIEWER_PORT=$(free_port)
while [ "$VIEWER_PORT" = "$API_PORT" ]; do VIEWER_PORT=$(free_port); done
cleanup() {
  if [ "${KEEP_CONTAINER:-0}" != 1 ]; then
    podman rm -f -t 5 "$NAME" >/dev/null 2>&1 || true
  fi
}
trap cleanup EXIT
podman rm -f "$NAME" >/dev/null 2>&1 || true
log "podman run $IMAGE (API on 127.0.0.1:$API_PORT, viewer on 127.0.0.1:$VIEWER_PORT)"
podman run -d --name "$NAME" "${RUNTIME[@]}" "${LIMITS[@]}" \
  -p "127.0.0.1:$API_PORT:8000" -p "127.0.0.1:$VIEWER_PORT:8080" "$IMAGE" 2>&1 \
  | grep -v 'unable to get systemd connection' || true
[ "$(podman inspect --format '{{.State.Running}}' "$NAME" 2>/dev/null)" = true ] \
  || fail "the container did not start"


# podman schedules health checks through systemd timers, which these machines lack: run the
# image's own HEALTHCHECK command by hand until it passes.
log "waiting for the health check"
t0=$(date +%s)
until podman healthcheck run "$NAME" >/dev/null 2>&1; do
  [ "$(podman inspect --format '{{.State.Running}}' "$NAME")" = true ] \
    || { podman logs "$NAME" | tail -40; fail "the container stopped"; }
  (($(date +%s) - t0 < 180)) || { podman logs "$NAME" | tail -40; fail "not healthy after 180 s"; }
  sleep 2
done
echo "healthy after $(($(date +%s) - t0)) s ($(podman inspect --format '{{.State.Health.Status}}' "$NAME" 2>/dev/null || echo '?'))"

uid=$(podman exec "$NAME" id -u)
[ "$uid" != 0 ] || fail "the server runs as root"
echo "server user id: $uid ($(podman exec "$NAME" id -un))"

# --------------------------------------------------------------------- 7. fetch
log "GET /api/logs and the viewer's page"
$PY - "$API_PORT" "$VIEWER_PORT" <<'EOF'
import json
import sys
import time
import urllib.request

api, viewer = (f"http://127.0.0.1:{p}" for p in sys.argv[1:3])
logs = json.load(urllib.request.urlopen(f"{api}/api/logs", timeout=30))
demo = [log for log in logs if log["name"] == "demo-office.mcap"]
assert demo, f"no demo log in /api/logs: {logs}"
d = demo[0]
assert d["kind"] == "runlog" and d["complete"] and d["frames"] == 300, d
m = d["metrics"]
print(f"/api/logs: {len(logs)} log(s); demo-office.mcap: {d['frames']} frames, "
      f"ATE {m['ate_rmse']:.4f} m, landmark F1 {m['landmark_f1']:.3f}, {d['size']} bytes")
index = urllib.request.urlopen(f"{api}/", timeout=30).read().decode()
assert "Start a run" in index, "no index page"
frame = json.load(urllib.request.urlopen(f"{api}/api/logs/demo-office.mcap/frames/299", timeout=30))
assert frame["frame"] == 299 and frame["landmarks"], "no frame state"
end = time.monotonic() + 120
while True:
    try:
        page = urllib.request.urlopen(f"{viewer}/", timeout=10).read().decode(errors="replace")
        break
    except OSError as exc:
        if time.monotonic() > end:
            raise SystemExit(f"the viewer did not answer on {viewer}: {exc}")
        time.sleep(1)
assert "<html" in page.lower(), page[:200]
status = json.load(urllib.request.urlopen(f"{api}/api/viewer", timeout=30))
assert status["running"] and status["log"] == "demo-office.mcap", status
print(f"viewer page: {len(page)} bytes of HTML; the viewer shows {status['log']}")
EOF

# --------------------------------------------------------------------- 8. report
size=$(podman image inspect --format '{{.Size}}' "$IMAGE")
base_size=$(podman image inspect --format '{{.Size}}' "$BASE_REF")
log "docker-test passed"
echo "image $IMAGE: $((size / 1000000)) MB (base image $BASE_REF: $((base_size / 1000000)) MB)"
