#!/usr/bin/env bash
# Build the server images (Dockerfile targets `slim` and `torch`) and, when asked, the
# simulator worker (`sim`) with podman, without a Docker daemon and without pulling from a
# container registry, then smoke-test the servers.
#
#   scripts/build_images.sh                      # slim and torch
#   TARGETS=torch scripts/build_images.sh        # only one
#   TARGETS="slim sim" scripts/build_images.sh   # what deploy/ uses (make test-deploy)
#
# Steps: install podman/runc/debootstrap if missing; make the base image (a debootstrapped
# Debian with python3.11 + venv, imported as $BASE_IMAGE; cached); assemble a temporary build
# context (the repository's files, the host's CPU torch wheel, the host's pip CA settings, the
# ONNX export of the shipped model); build; run each image on a free port, wait for gRPC
# health SERVING from the host, run the image's own HEALTHCHECK, send one Predict with the
# host's client library; stop. The last line printed is one JSON object.
#
# Environment: TARGETS ("slim torch"; also "sim"), BASE_IMAGE (localhost/xil-base:<suite>), REBUILD_BASE=1,
# DEBIAN_MIRROR / SUITE (default: this host's apt mirror and release), ONNX_MODEL_DIR (an
# existing export to use instead of running `xil export`), SKIP_TESTS=1, KEEP_CONTEXT=1.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PY:-$REPO/.venv/bin/python}"
XIL="${XIL:-$REPO/.venv/bin/xil}"
TARGETS="${TARGETS:-slim torch}"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"
SHIPPED_MODEL="$REPO/models/lift-state-beso"
PODMAN=(podman --runtime runc)
# The ulimits: runc may not raise them past this host's (containers here cannot otherwise start).
ULIMITS=(--ulimit nofile=1024:1024 --ulimit nproc=1024:1024)
# --format docker keeps HEALTHCHECK (the OCI image format has no field for it).
BUILD_FLAGS=(--format docker --network host "${ULIMITS[@]}")

log() { printf 'build_images: %s\n' "$*" >&2; }

# ------------------------------------------------------------------ results and cleanup
declare -A RESULT=()
CONTAINERS=()
TMPDIRS=()
STAGE="start"

emit_json() {
    # One JSON line from RESULT (values are JSON literals: numbers, true/false, "strings").
    local body="" key
    for key in "${!RESULT[@]}"; do body+="${body:+, }\"$key\": ${RESULT[$key]}"; done
    "$PY" -c 'import json, sys; print(json.dumps(json.loads(sys.argv[1]), sort_keys=True))' "{$body}"
}

cleanup() {
    local rc=$? c d
    trap - EXIT INT TERM
    for c in "${CONTAINERS[@]}"; do "${PODMAN[@]}" rm -f -t 5 "$c" >/dev/null 2>&1 || true; done
    for d in "${TMPDIRS[@]}"; do
        if [[ "${KEEP_CONTEXT:-0}" == 1 && "$d" == *xil-ctx* ]]; then log "kept $d"; else rm -rf "$d"; fi
    done
    if ((rc != 0)); then
        RESULT[ok]=false
        RESULT[failed_stage]="\"$STAGE\""
        log "failed during: $STAGE (exit $rc)"
    fi
    emit_json || true
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# ------------------------------------------------------------------ tools
STAGE="install tools"
missing=()
for pkg in podman runc debootstrap; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if ((${#missing[@]})); then
    log "installing ${missing[*]}"
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${missing[@]}"
fi
[[ -x "$PY" ]] || { log "no $PY: run 'make install' first"; exit 1; }

# ------------------------------------------------------------------ base image
# shellcheck disable=SC1091
SUITE="${SUITE:-$(. /etc/os-release && echo "${VERSION_CODENAME:-bookworm}")}"
BASE_IMAGE="${BASE_IMAGE:-localhost/xil-base:$SUITE}"

apt_uri() {  # the first URI of this host's apt sources whose path ends in /$1
    cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources 2>/dev/null |
        awk '/^[[:space:]]*#/ {next}
             /^URIs:/ {for (i = 2; i <= NF; i++) print $i}
             /^deb[[:space:]]/ {for (i = 2; i <= NF; i++) if ($i ~ /^[a-z]+:\/\//) {print $i; break}}' |
        sed 's:/*$::' | grep -m1 -E "/$1\$" || true
}
MIRROR="${DEBIAN_MIRROR:-$(apt_uri debian)}"
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
SECURITY_MIRROR="${DEBIAN_SECURITY_MIRROR:-$(apt_uri debian-security)}"
SECURITY_MIRROR="${SECURITY_MIRROR:-http://deb.debian.org/debian-security}"

STAGE="base image"
if [[ "${REBUILD_BASE:-0}" == 1 ]] || ! "${PODMAN[@]}" image exists "$BASE_IMAGE"; then
    rootfs="$(mktemp -d /var/tmp/xil-rootfs.XXXXXX)"
    TMPDIRS+=("$rootfs")
    log "debootstrap $SUITE from $MIRROR into $rootfs"
    debootstrap --variant=minbase --include=python3.11,python3.11-venv,python3-venv,ca-certificates \
        "$SUITE" "$rootfs" "$MIRROR" >&2
    cat >"$rootfs/etc/apt/sources.list" <<EOF
deb $MIRROR $SUITE main
deb $MIRROR $SUITE-updates main
deb $SECURITY_MIRROR $SUITE-security main
EOF
    log "applying $SUITE-updates and $SUITE-security"
    chroot "$rootfs" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin DEBIAN_FRONTEND=noninteractive \
        sh -c 'apt-get update -q && apt-get -y -q upgrade && apt-get clean' >&2
    rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/* "$rootfs"/var/log/*.log \
        "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* \
        "$rootfs"/usr/share/locale/*
    : >"$rootfs/etc/resolv.conf"
    [[ "${REBUILD_BASE:-0}" == 1 ]] && "${PODMAN[@]}" rmi -f "$BASE_IMAGE" >/dev/null 2>&1 || true
    tar --numeric-owner -C "$rootfs" -cf - . |
        "${PODMAN[@]}" import --change 'CMD ["/bin/bash"]' --change 'ENV LANG=C.UTF-8' - "$BASE_IMAGE" >&2
    rm -rf "$rootfs"
    log "imported $BASE_IMAGE"
else
    log "base image $BASE_IMAGE exists (REBUILD_BASE=1 remakes it)"
fi

image_mb() {  # size of an image in MB (10^6 bytes)
    "${PODMAN[@]}" image inspect --format '{{.Size}}' "$1" | awk '{printf "%.1f", $1 / 1e6}'
}
RESULT[base_image]="\"$BASE_IMAGE\""
RESULT[base_image_mb]="$(image_mb "$BASE_IMAGE")"

# ------------------------------------------------------------------ build context
STAGE="build context"
ctx="$(mktemp -d /var/tmp/xil-ctx.XXXXXX)"
TMPDIRS+=("$ctx")
# The repository's tracked and untracked-but-not-ignored files, as they are in the worktree.
(cd "$REPO" && git ls-files -z --cached --others --exclude-standard |
    tar --null -T - --ignore-failed-read -cf - 2>/dev/null) | tar -C "$ctx" -xf -

# pip settings that must hold inside the build: the CA bundle (an egress proxy's CA is in the
# host's). file:// indexes and find-links are host paths, useless in a build; proxies in the
# environment are passed to RUN steps by podman itself.
pip_get() { "$PY" -m pip config get "$1" 2>/dev/null || true; }
cert="${PIP_CERT:-$(pip_get global.cert)}"
cert="${cert:-${SSL_CERT_FILE:-}}"
{
    echo "# written by scripts/build_images.sh for the build stages only"
    echo "[global]"
    if [[ -n "$cert" && -f "$cert" ]]; then
        cp "$cert" "$ctx/scripts/container/pip/ca-certificates.crt"
        echo "cert = /tmp/pip/ca-certificates.crt"
    fi
    for key in index-url extra-index-url; do
        urls="$(pip_get "global.$key" | tr ' ' '\n' | grep -E '^https?://' | tr '\n' ' ' || true)"
        [[ -n "${urls// /}" ]] && echo "$key = $urls"
    done
} >"$ctx/scripts/container/pip/pip.conf"

if [[ " $TARGETS " == *" torch "* ]]; then
    STAGE="torch wheel"
    wheel=""
    for dir in ${PIP_FIND_LINKS:-} $(pip_get global.find-links) /opt/wheels; do
        dir="${dir#file://}"
        for f in "$dir"/torch-"$TORCH_VERSION"+cpu-cp311-*.whl; do [[ -f "$f" ]] && wheel="$f" && break 2; done
    done
    if [[ -n "$wheel" ]]; then
        cp -l "$wheel" "$ctx/scripts/container/wheels/" 2>/dev/null || cp "$wheel" "$ctx/scripts/container/wheels/"
        log "torch wheel: $wheel"
        RESULT[torch_wheel]="\"$(basename "$wheel")\""
    else
        log "no local torch-$TORCH_VERSION+cpu cp311 wheel: the build fetches it from the PyTorch CPU index"
    fi
fi

if [[ " $TARGETS " == *" slim "* ]]; then
    STAGE="onnx export"
    onnx_dir="$ctx/models/lift-state-beso-onnx"
    if [[ -n "${ONNX_MODEL_DIR:-}" ]]; then
        rm -rf "$onnx_dir" && cp -r "$ONNX_MODEL_DIR" "$onnx_dir"
    else
        rm -rf "$onnx_dir"
        log "xil export --model models/lift-state-beso --out $onnx_dir"
        "$XIL" export --model "$SHIPPED_MODEL" --out "$onnx_dir" >&2
    fi
    RESULT[onnx_model_files]="$(find "$onnx_dir" -type f | wc -l)"
fi

# ------------------------------------------------------------------ build
build() {  # build target $1 as xil-server:$1; drop the image it replaces if left untagged
    local target=$1 tag="xil-server:$1" old new t0
    old="$("${PODMAN[@]}" image inspect --format '{{.Id}}' "$tag" 2>/dev/null || true)"
    t0=$SECONDS
    log "building $tag (target $target, BASE=$BASE_IMAGE)"
    "${PODMAN[@]}" build "${BUILD_FLAGS[@]}" --build-arg "BASE=$BASE_IMAGE" \
        --target "$target" -t "$tag" "$ctx" 2>&1 | tee -a "$ctx/build.log" >&2
    new="$("${PODMAN[@]}" image inspect --format '{{.Id}}' "$tag")"
    if [[ -n "$old" && "$old" != "$new" ]]; then "${PODMAN[@]}" rmi "$old" >/dev/null 2>&1 || true; fi
    RESULT[${target}_build_s]=$((SECONDS - t0))
    RESULT[${target}_image_mb]="$(image_mb "$tag")"
    log "$tag: $(image_mb "$tag") MB"
}
for target in $TARGETS; do
    STAGE="build $target"
    build "$target"
done
# Each build leaves its build stages' images as untagged cache. Those of earlier builds that
# this one no longer used (superseded by a source change) are removed; only images carrying
# the Dockerfile's xil-server.stage label of a stage built now are considered.
prune_stale_stages() {
    local labels=() label id used
    used="$(grep -oE -- '^--> [0-9a-f]{11}' "$ctx/build.log" | awk '{print $2}' | sort -u)"
    for target in $TARGETS; do labels+=("$target-build"); done
    [[ " $TARGETS " == *" slim "* && " $TARGETS " == *" torch "* ]] && labels+=(build)
    for label in "${labels[@]}"; do
        for id in $("${PODMAN[@]}" images -q --no-trunc --filter dangling=true \
            --filter "label=xil-server.stage=$label"); do
            id="${id#sha256:}"
            grep -qx "${id:0:11}" <<<"$used" && continue
            "${PODMAN[@]}" rmi "$id" >/dev/null 2>&1 && log "removed stale $label image ${id:0:12}" || true
        done
    done
}
STAGE="prune"
prune_stale_stages

if [[ " $TARGETS " == *" slim "* ]]; then
    STAGE="slim torch check"
    if "${PODMAN[@]}" run --rm --network none "${ULIMITS[@]}" xil-server:slim python -c "import torch" >/dev/null 2>&1; then
        RESULT[slim_has_torch]=true
        log "error: torch is importable in xil-server:slim"
        exit 1
    fi
    RESULT[slim_has_torch]=false
fi

# ------------------------------------------------------------------ smoke tests
free_port() { "$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

smoke() {  # run image target $1 (extra podman run args after it), check health and Predict
    local target=$1 port name cid reply
    shift
    port="$(free_port)"
    name="xil-smoke-$target-$$"
    log "starting xil-server:$target on 127.0.0.1:$port"
    CONTAINERS+=("$name")  # before the run: a container that fails to start is removed too
    cid="$("${PODMAN[@]}" run -d --name "$name" --network host "${ULIMITS[@]}" -e "XIL_PORT=$port" "$@" "xil-server:$target")"
    if ! "$PY" "$REPO/scripts/container/healthcheck.py" --address "127.0.0.1:$port" --wait 180; then
        "${PODMAN[@]}" logs "$cid" >&2 || true
        return 1
    fi
    RESULT[${target}_serving]=true
    # The image's own HEALTHCHECK command, run inside the container.
    if "${PODMAN[@]}" healthcheck run "$cid" >&2; then
        RESULT[${target}_healthcheck_ok]=true
    else
        RESULT[${target}_healthcheck_ok]=false
    fi
    reply="$("$PY" "$REPO/scripts/container/smoke_predict.py" "127.0.0.1:$port")" || {
        log "predict failed: $reply"
        RESULT[${target}_predict_ok]=false
        return 1
    }
    log "predict ($target): $reply"
    RESULT[${target}_predict_ok]="$("$PY" -c 'import json, sys; print(json.dumps(json.loads(sys.argv[1])["ok"]))' "$reply")"
    RESULT[${target}_runtime]="$("$PY" -c 'import json, sys; print(json.dumps(json.loads(sys.argv[1])["runtime"]))' "$reply")"
    RESULT[${target}_action_shape]="$("$PY" -c 'import json, sys; print(json.dumps(json.loads(sys.argv[1])["shape"]))' "$reply")"
    "${PODMAN[@]}" stop -t 15 "$cid" >/dev/null
    RESULT[${target}_exit_code]="$("${PODMAN[@]}" inspect --format '{{.State.ExitCode}}' "$cid")"
    "${PODMAN[@]}" rm -f "$cid" >/dev/null
}

if [[ "${SKIP_TESTS:-0}" != 1 ]]; then
    if [[ " $TARGETS " == *" slim "* ]]; then
        STAGE="smoke slim"
        smoke slim  # the baked-in ONNX export
    fi
    if [[ " $TARGETS " == *" torch "* ]]; then
        STAGE="smoke torch"
        # A mounted model directory instead of the baked-in one (-v + XIL_MODEL).
        mnt="$(mktemp -d /var/tmp/xil-model.XXXXXX)"
        TMPDIRS+=("$mnt")
        cp -r "$SHIPPED_MODEL" "$mnt/mounted" && chmod -R a+rX "$mnt"
        smoke torch -v "$mnt/mounted:/models/mounted:ro" -e XIL_MODEL=/models/mounted
    fi
fi

STAGE="done"
RESULT[ok]=true
