#!/usr/bin/env bash
# Install (or upgrade) vrfb-ems as a systemd service, from its locked set of dependencies. Idempotent.
#
#   sudo deploy/install.sh                 install or upgrade, enable the unit (does not start it)
#   sudo deploy/install.sh --start         ... and (re)start the service
#   sudo deploy/install.sh --wheels DIR    ... offline: from a folder made by deploy/build-wheels.sh
#   sudo deploy/install.sh --rollback      back to the environment before the last upgrade (and again:
#                                          forward), restarting a running service
#   deploy/install.sh --dry-run            print what would be done and the locked set, change nothing
#   sudo deploy/install.sh --uninstall [--purge]
#                                          stop, disable, remove the unit and the program; --purge also
#                                          removes the configuration, the data and the user
#   deploy/install.sh --program-only       only the program (no user, configuration, data folder or
#                                          unit); needs no root, with --prefix DIR a folder you can write
#   --prefix DIR                           where the program goes (default /opt/vrfb-ems)
#
# Layout: each install or upgrade builds a fresh environment in PREFIX/envs/<UTC time> from
# deploy/requirements.lock (exactly those versions; `pip check` must pass) and then switches the link
# PREFIX/venv to it; PREFIX/previous links to the one before (kept for --rollback), older ones are
# removed. A failed upgrade leaves the running environment untouched. Configuration
# /etc/vrfb-ems/site.yaml (created from the reference-site example only if absent: an edited file is
# never overwritten), data /var/lib/vrfb-ems, unit /etc/systemd/system/vrfb-ems.service, user and
# group vrfb-ems. Environment: PYTHON (interpreter for the environments, default python3, 3.11 or newer).
set -euo pipefail

NAME=vrfb-ems
PREFIX=/opt/vrfb-ems
CONF_DIR=/etc/vrfb-ems
CONF=$CONF_DIR/site.yaml
DATA_DIR=/var/lib/vrfb-ems
UNIT_DIR=/etc/systemd/system
UNIT=$NAME.service
PYTHON=${PYTHON:-python3}
SOURCE=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
LOCK=$SOURCE/deploy/requirements.lock

DRY_RUN=0
START=0
UNINSTALL=0
PURGE=0
ROLLBACK=0
PROGRAM_ONLY=0
WHEELS=

usage() {
    sed -n '2,26p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
}

while [[ $# -gt 0 ]]; do
    case $1 in
        --dry-run) DRY_RUN=1 ;;
        --start) START=1 ;;
        --uninstall) UNINSTALL=1 ;;
        --purge) PURGE=1 ;;
        --rollback) ROLLBACK=1 ;;
        --program-only) PROGRAM_ONLY=1 ;;
        --wheels | --prefix)
            [[ $# -ge 2 && -n $2 ]] || { echo "install.sh: $1 needs a folder (see --help)" >&2; exit 2; }
            if [[ $1 == --wheels ]]; then WHEELS=$2; else PREFIX=${2%/}; fi
            shift
            ;;
        -h | --help) usage; exit 0 ;;
        *) echo "install.sh: unknown option ${1:0:60} (see --help)" >&2; exit 2 ;;
    esac
    shift
done
if [[ $PURGE == 1 && $UNINSTALL == 0 ]]; then
    echo "install.sh: --purge goes with --uninstall" >&2
    exit 2
fi
if [[ $ROLLBACK == 1 && ($UNINSTALL == 1 || -n $WHEELS) ]]; then
    echo "install.sh: --rollback goes alone (with --dry-run, --prefix, --program-only)" >&2
    exit 2
fi
[[ $PREFIX == /* ]] || PREFIX=$(pwd)/$PREFIX
VENV=$PREFIX/venv
ENVS=$PREFIX/envs
PREVIOUS=$PREFIX/previous

# Every change goes through run: printed, and executed unless --dry-run.
run() {
    echo "+ $*"
    if [[ $DRY_RUN == 0 ]]; then
        "$@"
    fi
}
note() { echo "= $*"; }
die() { echo "install.sh: $*" >&2; exit 1; }

if [[ $DRY_RUN == 0 && $PROGRAM_ONLY == 0 && $(id -u) != 0 ]]; then
    die "run as root (or with --dry-run to see the steps, or --program-only --prefix DIR)"
fi
have_systemd() { [[ $PROGRAM_ONLY == 0 && -d /run/systemd/system ]]; }

# The environment a link points at, as a path under PREFIX (empty when the link is missing).
target_of() { if [[ -L $1 ]]; then echo "$PREFIX/$(readlink "$1")"; fi; }

# Point `link` at `target` (a path under PREFIX) atomically: a new link renamed over the old one.
relink() {
    local link=$1 target=$2
    run ln -sfn "${target#"$PREFIX"/}" "$link.new"
    run mv -Tf "$link.new" "$link"
}

restart_if_running() {
    if have_systemd; then run systemctl try-restart "$UNIT"; fi
}

uninstall() {
    if [[ $PROGRAM_ONLY == 0 ]]; then
        if have_systemd; then
            run systemctl disable --now "$UNIT" || true
        fi
        run rm -f "$UNIT_DIR/$UNIT"
        if have_systemd; then run systemctl daemon-reload; fi
    fi
    run rm -rf "$VENV" "$PREVIOUS" "$ENVS"
    run rmdir --ignore-fail-on-non-empty "$PREFIX"
    if [[ $PURGE == 1 ]]; then
        run rm -rf "$CONF_DIR" "$DATA_DIR" "/var/cache/$NAME"
        if getent passwd "$NAME" >/dev/null; then run userdel "$NAME"; fi
        if getent group "$NAME" >/dev/null; then run groupdel "$NAME"; fi
    else
        note "kept $CONF_DIR and $DATA_DIR (telemetry); --purge removes them"
    fi
}

rollback() {
    local current previous
    current=$(target_of "$VENV")
    previous=$(target_of "$PREVIOUS")
    [[ -n $previous && -x $previous/bin/vrfb-ems ]] \
        || die "no previous environment to roll back to in $PREFIX (there is one after an upgrade)"
    relink "$VENV" "$previous"
    if [[ -n $current ]]; then relink "$PREVIOUS" "$current"; fi
    note "venv -> ${previous#"$PREFIX"/}; previous -> ${current#"$PREFIX"/} (--rollback again goes back)"
    restart_if_running
}

if [[ $UNINSTALL == 1 ]]; then
    uninstall
    exit 0
fi
if [[ $ROLLBACK == 1 ]]; then
    rollback
    if [[ $DRY_RUN == 1 ]]; then echo; echo "dry run: nothing was changed"; fi
    exit 0
fi

# --- checks before changing anything
[[ -f $SOURCE/pyproject.toml ]] || die "no pyproject.toml in $SOURCE: run the script from a source tree"
[[ -f $SOURCE/deploy/$UNIT ]] || die "missing $SOURCE/deploy/$UNIT"
[[ -f $LOCK ]] || die "missing $LOCK: run python3 tasks.py lock"
command -v "$PYTHON" >/dev/null || die "$PYTHON not found; set PYTHON=/path/to/python3.11"
"$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' \
    || die "$PYTHON is $("$PYTHON" -V 2>&1); vrfb-ems needs Python 3.11 or newer"
"$PYTHON" -c 'import venv, ensurepip' 2>/dev/null \
    || die "$PYTHON has no venv/ensurepip (Debian/Ubuntu: apt install python3-venv)"
# The lock must be the one of this source tree's dependencies (one line on stderr if not).
"$PYTHON" "$SOURCE/deploy/lock.py" --check >/dev/null || exit 1

PIP_FROM=()
if [[ -n $WHEELS ]]; then
    [[ -d $WHEELS ]] || die "--wheels $WHEELS: no such folder"
    WHEELS=$(cd "$WHEELS" && pwd)
    [[ -f $WHEELS/SHA256SUMS && -f $WHEELS/requirements.lock ]] \
        || die "$WHEELS has no SHA256SUMS or requirements.lock: make it with deploy/build-wheels.sh"
    (cd "$WHEELS" && sha256sum --check --quiet --strict SHA256SUMS >/dev/null 2>&1) \
        || die "$WHEELS: a file does not match its SHA256SUMS (damaged or changed): build the folder again"
    cmp -s "$WHEELS/requirements.lock" "$LOCK" \
        || die "$WHEELS was made for another lock than $LOCK: build it again with deploy/build-wheels.sh"
    PIP_FROM=(--no-index --find-links "$WHEELS")
    note "offline: every package from $WHEELS (checksums verified), no package index"
fi

mapfile -t PINS < <(grep -v '^[[:space:]]*#' "$LOCK" | grep -v '^[[:space:]]*$')
note "the locked set ($LOCK, ${#PINS[@]} packages):"
for pin in "${PINS[@]}"; do echo "    $pin"; done
PIP_PIN=$(printf '%s\n' "${PINS[@]}" | grep -i '^pip==' || true)
[[ -n $PIP_PIN ]] || die "$LOCK pins no pip: run python3 tasks.py lock"

# --- user and group
if [[ $PROGRAM_ONLY == 0 ]]; then
    if getent passwd "$NAME" >/dev/null; then
        note "user $NAME exists (kept)"
    else
        run useradd --system --user-group --home-dir "$DATA_DIR" --no-create-home \
            --shell /usr/sbin/nologin --comment "vrfb-ems energy management" "$NAME"
    fi
    if getent group dialout >/dev/null; then
        # Serial ports (Modbus RTU) belong to dialout on Debian-like systems.
        run usermod --append --groups dialout "$NAME"
    fi
fi

# --- program: a fresh environment from the lock, then the switch
if [[ -d $VENV && ! -L $VENV ]]; then
    # An install made before environments were kept side by side: move it in as the previous one. A venv
    # is not relocatable: the paths written into its bin/ scripts follow it.
    LEGACY=$ENVS/legacy
    note "$VENV is an environment of the former layout: kept as $LEGACY, for --rollback"
    run install -d -m 0755 "$ENVS"
    run mv -T "$VENV" "$LEGACY"
    if [[ $DRY_RUN == 0 ]]; then
        { grep -rlI --null -F "$VENV" "$LEGACY/bin" || true; } | xargs -0 -r sed -i "s|$VENV|$LEGACY|g"
    else
        echo "+ rewrite $VENV to $LEGACY in $LEGACY/bin"
    fi
    relink "$VENV" "$LEGACY"
fi
CURRENT=$(target_of "$VENV")
STAMP=$(date -u +%Y%m%dT%H%M%SZ)
NEW=$ENVS/$STAMP
n=1
while [[ -e $NEW ]]; do NEW=$ENVS/$STAMP-$n; n=$((n + 1)); done

build_env() {
    run install -d -m 0755 "$ENVS" || return 1
    run "$PYTHON" -m venv "$NEW" || return 1
    local pip=("$NEW/bin/python" -m pip --disable-pip-version-check --no-input)
    # pip first (its own pinned version), then exactly the locked set, then the package itself, built
    # with the locked setuptools; nothing is resolved, so `pip check` proves the set complete.
    run "${pip[@]}" install --quiet "${PIP_FROM[@]}" --no-deps "$PIP_PIN" || return 1
    run "${pip[@]}" install --quiet "${PIP_FROM[@]}" --no-deps --requirement "$LOCK" || return 1
    run "${pip[@]}" install --quiet "${PIP_FROM[@]}" --no-deps --no-build-isolation "$SOURCE" || return 1
    run "${pip[@]}" check || return 1
    # the lock it was made from, kept in it: `vrfb-ems doctor` compares what is installed with it
    run install -m 0644 "$LOCK" "$NEW/vrfb-ems.lock" || return 1
    # every module the daemon loads, on the example configuration
    run "$NEW/bin/vrfb-ems" check-config "$SOURCE/config/site.yaml" || return 1
}
if ! build_env; then
    [[ $DRY_RUN == 1 ]] || rm -rf "$NEW"
    die "the new environment could not be built (removed; ${CURRENT:-nothing} still in place)"
fi

# --- configuration: created once, never overwritten
if [[ $PROGRAM_ONLY == 0 ]]; then
    run install -d -m 0755 "$CONF_DIR"
    if [[ -f $CONF ]]; then
        note "$CONF exists (kept; compare with $SOURCE/config/site.yaml after an upgrade)"
    else
        echo "+ write $CONF from $SOURCE/config/site.yaml (data_dir $DATA_DIR)"
        if [[ $DRY_RUN == 0 ]]; then
            tmp=$(mktemp)
            {
                cat "$SOURCE/config/site.yaml"
                cat <<EOF

daemon:
  data_dir: $DATA_DIR          # telemetry.sqlite and the forecast decision live here

# The devices: the defaults point at the software plant on loopback. For the real site, e.g.:
# devices:
#   pv_meter:         {map: circutor-cvm-1d, host: 192.168.1.20, port: 502, device_id: 1}
#   grid_meter:       {map: circutor-cvm-1d, host: 192.168.1.20, port: 502, device_id: 2}
#   battery_inverter: {map: ingeteam-sun-storage, host: 192.168.1.30, port: 502, device_id: 1}
EOF
            } >"$tmp"
            install -m 0640 -o root -g "$NAME" "$tmp" "$CONF"
            rm -f "$tmp"
        fi
    fi
    # with the new environment, before it is switched to: a configuration it refuses stops the upgrade
    if ! run "$NEW/bin/vrfb-ems" check-config "$CONF"; then
        [[ $DRY_RUN == 1 ]] || rm -rf "$NEW"
        die "the new version refuses $CONF (see above): fix it and run the installer again"
    fi
fi

# --- the switch: the new environment in, the one before kept for --rollback, older ones removed
if [[ -n $CURRENT ]]; then relink "$PREVIOUS" "$CURRENT"; fi
relink "$VENV" "$NEW"
if [[ -d $ENVS ]]; then
    for env in "$ENVS"/*; do
        [[ -e $env && $env != "$NEW" && $env != "$CURRENT" ]] || continue
        run rm -rf "$env"
    done
fi

if [[ $PROGRAM_ONLY == 0 ]]; then
    # --- data folder (systemd's StateDirectory= also creates it; here for a first manual run)
    run install -d -m 0750 -o "$NAME" -g "$NAME" "$DATA_DIR"

    # --- the unit (its ExecStart names the program's place)
    if [[ $PREFIX == /opt/vrfb-ems ]]; then
        run install -m 0644 "$SOURCE/deploy/$UNIT" "$UNIT_DIR/$UNIT"
    else
        echo "+ install $UNIT_DIR/$UNIT with /opt/vrfb-ems replaced by $PREFIX"
        if [[ $DRY_RUN == 0 ]]; then
            tmp=$(mktemp)
            sed "s|/opt/vrfb-ems|$PREFIX|g" "$SOURCE/deploy/$UNIT" >"$tmp"
            install -m 0644 "$tmp" "$UNIT_DIR/$UNIT"
            rm -f "$tmp"
        fi
    fi
    if have_systemd || [[ $DRY_RUN == 1 ]]; then
        run systemctl daemon-reload
        run systemctl enable "$UNIT"
        if [[ $START == 1 ]]; then
            run systemctl restart "$UNIT"
        else
            # An upgrade of a running service takes effect now; a first install waits for the operator.
            run systemctl try-restart "$UNIT"
        fi
    else
        note "systemd is not running here: the unit is installed but not enabled"
    fi
fi

if [[ $DRY_RUN == 1 ]]; then
    echo
    echo "dry run: nothing was changed"
    exit 0
fi
if [[ $PROGRAM_ONLY == 1 ]]; then
    note "installed: $VENV -> ${NEW#"$PREFIX"/}${CURRENT:+ (previous: ${CURRENT#"$PREFIX"/})}"
    exit 0
fi
cat <<EOF

vrfb-ems is installed ($VENV -> ${NEW#"$PREFIX"/}${CURRENT:+; the previous environment is kept: deploy/install.sh --rollback}).
  configure the devices and setpoints:  $CONF   (then: $VENV/bin/vrfb-ems check-config $CONF)
  commission the devices:                deploy/README.md, "Commissioning"
  start:                                 systemctl start $NAME
  status and logs:                       systemctl status $NAME; journalctl -u $NAME -f
  metrics and health:                    curl http://127.0.0.1:9108/metrics; curl http://127.0.0.1:9108/healthz
  the live page, the state in force:     http://127.0.0.1:9108/ ; $VENV/bin/vrfb-ems status --config $CONF
EOF
