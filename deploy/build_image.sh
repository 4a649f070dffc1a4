#!/usr/bin/env bash
# Build the monopair image without a Docker engine or an image registry, run the server from
# it, and check /readyz, the image's HEALTHCHECK command, one /v1/detect and a SIGTERM drain.
#
#   sudo bash deploy/build_image.sh [--model FILE] [--tag NAME] [--port N] [--keep]
#                                   [--wheelhouse-only] [--rebuild-base] [--no-run]
#                                   [--skip-build]
#
# Steps (each timed; a summary with the image size is printed and written to
# deploy/build/report.json):
#   1. wheelhouse  pip wheel, on the host, of the runtime dependencies in pyproject.toml
#                  (plus setuptools/wheel to build this project offline in the image);
#   2. base image  debootstrap bookworm minbase + python3 + python3-venv (Debian's Python
#                  3.11), imported with buildah from scratch (cached across runs);
#   3. context     the repository's files as git sees them (tracked + untracked, not ignored),
#                  with the wheelhouse and, with --model, that ONNX file as the default model;
#   4. build       buildah bud --storage-driver vfs --isolation chroot --pull=never, offline;
#   5. run         the image's own ENTRYPOINT + CMD under buildah run (host network, the
#                  image's user), then the checks.
# Needs root, buildah and debootstrap (apt-get install -y buildah debootstrap).
set -euo pipefail

repo=$(cd "$(dirname "$0")/.." && pwd)
build="$repo/deploy/build"
wheelhouse="$repo/deploy/wheelhouse"
python="${PYTHON:-$repo/.venv/bin/python}"
tag="localhost/monopair:dev"
base_tag="localhost/monopair-base:bookworm-py311"
suite="bookworm"
# The Debian mirror for debootstrap: DEBIAN_MIRROR, else the one this machine's apt uses.
apt_mirror() {
  local uri
  uri=$(grep -hsE '^URIs:' /etc/apt/sources.list.d/*.sources 2>/dev/null | awk '{print $2}' | grep -v security | head -n1)
  [ -n "$uri" ] || uri=$(grep -hsE '^deb ' /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null | awk '{print $2}' | grep -v security | head -n1)
  printf '%s' "$uri"
}
mirror="${DEBIAN_MIRROR:-$(apt_mirror)}"
if [ -z "$mirror" ]; then
  echo "build_image.sh: no Debian mirror: set DEBIAN_MIRROR (none found in /etc/apt)" >&2
  exit 2
fi
port=18080
model=""
keep=0 wheelhouse_only=0 rebuild_base=0 run_checks=1 skip_build=0

while [ $# -gt 0 ]; do
    case "$1" in
        --model) model=$(realpath "$2"); shift ;;
        --tag) tag="$2"; shift ;;
        --port) port="$2"; shift ;;
        --keep) keep=1 ;;
        --wheelhouse-only) wheelhouse_only=1 ;;
        --rebuild-base) rebuild_base=1 ;;
        --no-run) run_checks=0 ;;
        --skip-build) skip_build=1 ;;  # only run the checks on an image built before
        -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
        *) echo "unknown option $1" >&2; exit 2 ;;
    esac
    shift
done

export STORAGE_DRIVER=vfs BUILDAH_ISOLATION=chroot
mkdir -p "$build"
now() { date +%s.%N; }
elapsed() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }
log() { printf '[build_image] %s\n' "$*" >&2; }
declare -A seconds

# --- 1. wheelhouse --------------------------------------------------------------------------
t=$(now)
mapfile -t requirements < <("$python" - "$repo/pyproject.toml" <<'EOF'
import sys, tomllib
project = tomllib.load(open(sys.argv[1], "rb"))["project"]
print("\n".join(project["dependencies"]))
print("setuptools>=68\nwheel")  # the build backend, to build monopair offline in the image
EOF
)
stamp=$(printf '%s\n' "${requirements[@]}" | sha256sum | cut -c1-16)
if [ "$(cat "$wheelhouse/.stamp" 2>/dev/null)" != "$stamp" ]; then
    log "wheelhouse: pip wheel ${#requirements[@]} requirements into deploy/wheelhouse"
    rm -rf "$wheelhouse" && mkdir -p "$wheelhouse"
    "$python" -m pip wheel --quiet --wheel-dir "$wheelhouse" "${requirements[@]}"
    echo "$stamp" > "$wheelhouse/.stamp"
else
    log "wheelhouse: up to date ($(find "$wheelhouse" -name '*.whl' | wc -l) wheels)"
fi
seconds[wheelhouse]=$(elapsed "$t")
if [ "$wheelhouse_only" = 1 ]; then exit 0; fi

command -v buildah >/dev/null || { echo "needs buildah (apt-get install -y buildah)" >&2; exit 1; }

# --- 2. base image from Debian packages -----------------------------------------------------
build_base() {
    if [ "$rebuild_base" = 1 ] || ! buildah inspect --type image "$base_tag" >/dev/null 2>&1; then
        command -v debootstrap >/dev/null || { echo "needs debootstrap" >&2; exit 1; }
        rootfs="$build/rootfs"
        rm -rf "$rootfs"
        log "base: debootstrap $suite minbase + python3 python3-venv"
        debootstrap --variant=minbase --include=python3,python3-venv "$suite" "$rootfs" "$mirror" \
            > "$build/debootstrap.log"
        rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
            "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/*
        tar -C "$rootfs" --numeric-owner -cf "$build/rootfs.tar" .
        ctr=$(buildah from scratch)
        buildah add "$ctr" "$build/rootfs.tar" / >/dev/null
        buildah config --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
            --env LANG=C.UTF-8 --cmd /bin/sh "$ctr"
        buildah commit --quiet "$ctr" "$base_tag" >/dev/null
        buildah rm "$ctr" >/dev/null
        rm -rf "$rootfs" "$build/rootfs.tar"
    fi
}

# --- 3. context: the repository as git sees it ----------------------------------------------
make_context() {
    context="$build/context"
    rm -rf "$context" && mkdir -p "$context"
    (cd "$repo" && git ls-files -z --cached --others --exclude-standard \
        | while IFS= read -r -d '' f; do [ -f "$f" ] && printf '%s\0' "$f"; done \
        | tar --null -T - -cf -) | tar -C "$context" -xf -
    mkdir -p "$context/deploy/wheelhouse"
    cp "$wheelhouse"/*.whl "$context/deploy/wheelhouse/"
    # the file models.runtime.DEFAULT_MODEL names (the Dockerfile asserts it is there)
    default_model=models/weights/monopair_lite_int8.onnx
    if [ -n "$model" ]; then
        log "context: default model <- $model"
        mkdir -p "$context/models/weights"
        cp "$model" "$context/$default_model"
    fi
    if [ ! -f "$context/$default_model" ]; then
        echo "no default model at $default_model (pass --model FILE)" >&2
        exit 1
    fi
}

# --- 4. build ---------------------------------------------------------------------------------
build_image() {
    log "build: buildah bud -> $tag"
    previous=$(buildah images --noheading --format '{{.ID}}' "$tag" 2>/dev/null || true)
    buildah bud --quiet --pull=never --format docker --layers=false \
        --ignorefile "$context/deploy/Dockerfile.dockerignore" \
        --build-arg PYTHON_IMAGE="$base_tag" -f "$context/deploy/Dockerfile" -t "$tag" \
        "$context" > "$build/bud.log"
    # the image this tag named before is now dangling: remove it (vfs stores full copies)
    if [ -n "$previous" ] && [ "$previous" != "$(buildah images --noheading --format '{{.ID}}' "$tag")" ]; then
        buildah rmi "$previous" >/dev/null 2>&1 || true
    fi
}
if [ "$skip_build" = 0 ]; then
    t=$(now); build_base; seconds[base]=$(elapsed "$t")
    t=$(now); make_context; seconds[context]=$(elapsed "$t")
    t=$(now); build_image; seconds[build]=$(elapsed "$t")
    log "build: done in ${seconds[build]} s"
fi

image_size=$(buildah images --noheading --format '{{.Size}}' "$tag")
base_size=$(buildah images --noheading --format '{{.Size}}' "$base_tag" 2>/dev/null || echo "")

report() {
    "$python" - "$build/report.json" "$tag" "$image_size" "$base_size" "$1" \
        "${seconds[wheelhouse]:-}" "${seconds[base]:-}" "${seconds[context]:-}" "${seconds[build]:-}" \
        "${seconds[run]:-}" "${checks:-}" <<'EOF'
import json, sys
out, tag, size, base, ok, wh, base_s, ctx, build, run, checks = sys.argv[1:]
num = lambda s: float(s) if s else None
report = {
    "image": tag, "ok": ok == "1",
    "image_size": size, "base_image_size": base,
    "seconds": {"wheelhouse": num(wh), "base_image": num(base_s), "context": num(ctx),
                "build": num(build), "run_checks": num(run)},
    "checks": json.loads(checks) if checks else {},
}
open(out, "w").write(json.dumps(report, indent=2) + "\n")
print(json.dumps(report, indent=2))
EOF
}

if [ "$run_checks" = 0 ]; then report 1; exit 0; fi

# --- 5. run the image's ENTRYPOINT + CMD and check it ------------------------------------------
t=$(now)
config=$(buildah inspect --type image "$tag" \
    | "$python" -c 'import json, sys; print(json.dumps(json.load(sys.stdin)["Docker"]["config"]))')
mapfile -t argv < <(printf '%s' "$config" | "$python" -c '
import json, sys
c = json.load(sys.stdin)
print("\n".join((c.get("Entrypoint") or []) + (c.get("Cmd") or [])))')
user=$(printf '%s' "$config" | "$python" -c 'import json,sys; print(json.load(sys.stdin)["User"])')
mapfile -t health < <(printf '%s' "$config" | "$python" -c '
import json, sys
print("\n".join(json.load(sys.stdin)["Healthcheck"]["Test"][1:]))')
ctr=$(buildah from --pull=never "$tag")
server_log="$build/server.log"
cleanup() {
    if [ -n "${server:-}" ] && kill -0 "$server" 2>/dev/null; then kill "$server" 2>/dev/null || true; fi
    if [ "$keep" = 0 ]; then buildah rm "$ctr" >/dev/null 2>&1 || true; fi
}
trap cleanup EXIT
log "run: ${argv[*]} as user $user on 127.0.0.1:$port"
buildah run --network host --user "$user" -e MONOPAIR_HOST=127.0.0.1 -e MONOPAIR_PORT="$port" \
    "$ctr" -- "${argv[@]}" > "$server_log" 2>&1 &
server=$!

(cd "$repo" && "$python" - "http://127.0.0.1:$port") > "$build/checks.json" <<'EOF'
import json, sys, time, urllib.request
from monopair.loadtest import multipart_body, synthetic_frame

base = sys.argv[1]
start = time.monotonic()
while True:
    try:
        with urllib.request.urlopen(base + "/readyz", timeout=2) as r:
            if r.status == 200:
                break
    except OSError:
        pass
    if time.monotonic() - start > 120:
        raise SystemExit("server not ready after 120 s")
    time.sleep(0.5)
ready_s = time.monotonic() - start
body, ctype = multipart_body(synthetic_frame())
req = urllib.request.Request(base + "/v1/detect", data=body, headers={"content-type": ctype})
tic = time.monotonic()
with urllib.request.urlopen(req, timeout=30) as r:
    answer = json.load(r)
    status = r.status
detect_ms = 1000 * (time.monotonic() - tic)
assert status == 200 and "detections" in answer, answer
with urllib.request.urlopen(base + "/v1/model", timeout=5) as r:
    model = json.load(r)
print(json.dumps({"ready_s": round(ready_s, 2), "detect_status": status,
                  "detect_ms": round(detect_ms, 1), "detections": len(answer["detections"]),
                  "timings_ms": answer.get("timings_ms", {}),
                  "model_sha256": model.get("sha256", "")}))
EOF
checks=$(cat "$build/checks.json")
log "checks: $checks"

# the image's HEALTHCHECK command, run inside the container against the live server
buildah run --network host --user "$user" -e MONOPAIR_PORT="$port" "$ctr" -- "${health[@]}"
log "checks: HEALTHCHECK command exits 0"

# SIGTERM to the server (PID 1 in a real container): it must drain and exit by itself
pid=$(ss -Hltnp "sport = :$port" | grep -o 'pid=[0-9]*' | head -1 | cut -d= -f2)
tic=$(now)
kill -TERM "$pid"
for _ in $(seq 1 100); do kill -0 "$server" 2>/dev/null || break; sleep 0.1; done
if kill -0 "$server" 2>/dev/null; then echo "server ignored SIGTERM for 10 s" >&2; exit 1; fi
wait "$server" || true  # its status is 1 or 143 either way; see below
stop_s=$(elapsed "$tic")
# uvicorn re-raises SIGTERM once it has drained (exit 143; buildah run reports it as 1), so
# judge the shutdown by the service's own log line, not by the exit status
drained=$(grep -c '"event": "shutdown", "drained": true' "$server_log" || true)
log "checks: SIGTERM -> stopped after $stop_s s, drained log lines: $drained"
checks=$(printf '%s' "$checks" | "$python" -c "
import json, sys
c = json.load(sys.stdin)
c.update(healthcheck_rc=0, sigterm_stop_s=$stop_s, sigterm_drained=$drained == 1)
print(json.dumps(c))")
seconds[run]=$(elapsed "$t")
if [ "$drained" != 1 ]; then report 0; exit 1; fi
report 1
