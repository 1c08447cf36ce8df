#!/usr/bin/env bash
# Make the folder of wheels for an offline install (deploy/install.sh --wheels DIR), on a machine that
# reaches the package index:
#
#   deploy/build-wheels.sh DIR [pip download options]
#
# It downloads exactly the locked set (deploy/requirements.lock: the daemon's dependencies, pip and the
# build backend), as wheels only, into DIR, copies the lock beside them and writes DIR/SHA256SUMS, which
# install.sh verifies before it installs anything. The wheels are those of this machine's Python and
# architecture; for another target, pass pip download's platform options, e.g.
#   deploy/build-wheels.sh DIR --platform manylinux2014_aarch64 --python-version 3.11 --implementation cp
# Copy DIR and the source tree to the target, then: sudo deploy/install.sh --wheels DIR
# Environment: PYTHON (the interpreter whose pip downloads, default python3, 3.11 or newer).
set -euo pipefail

PYTHON=${PYTHON:-python3}
SOURCE=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
LOCK=$SOURCE/deploy/requirements.lock

die() { echo "build-wheels.sh: $*" >&2; exit 1; }
if [[ $# -lt 1 || $1 == -h || $1 == --help ]]; then
    sed -n '2,14p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
    [[ $# -ge 1 ]] && exit 0 || exit 2
fi
DIR=$1
shift
[[ -f $LOCK ]] || die "missing $LOCK: run python3 tasks.py lock"
"$PYTHON" "$SOURCE/deploy/lock.py" --check >/dev/null || exit 1
mkdir -p "$DIR"
DIR=$(cd "$DIR" && pwd)

# A venv of its own for a known pip, whatever the system's pip is (or is not).
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
"$PYTHON" -m venv "$TMP/venv"
PIP=("$TMP/venv/bin/python" -m pip --disable-pip-version-check --no-input)
echo "+ pip download the locked set into $DIR"
"${PIP[@]}" download --quiet --no-deps --only-binary=:all: --requirement "$LOCK" --dest "$DIR" "$@"
cp "$LOCK" "$DIR/requirements.lock"

# Exactly one wheel per locked package: a folder reused for an older lock keeps no stale ones.
mapfile -t PINS < <(grep -v '^[[:space:]]*#' "$LOCK" | grep -v '^[[:space:]]*$')
wanted=()
for pin in "${PINS[@]}"; do
    name=${pin%%==*}
    version=${pin#*==}
    # wheel names spell a project's -, _ and . alike (and in any case): match them all
    pattern=$(echo "$name" | sed 's/[-_.]/[-_.]/g')
    found=$(find "$DIR" -maxdepth 1 -type f -iname "${pattern}-${version}-*.whl" -printf '%f\n' | head -1)
    [[ -n $found ]] || die "no wheel for $pin in $DIR"
    wanted+=("$found")
done
for f in "$DIR"/*.whl; do
    base=$(basename "$f")
    if ! printf '%s\n' "${wanted[@]}" | grep -qxF "$base"; then
        echo "- $base (not in the lock)"
        rm -f "$f"
    fi
done
(cd "$DIR" && sha256sum "${wanted[@]}" requirements.lock >SHA256SUMS)
echo "= $DIR: ${#wanted[@]} wheels ($(du -sh "$DIR" | cut -f1)), requirements.lock, SHA256SUMS"
