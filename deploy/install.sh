#!/usr/bin/env bash
# Install (or upgrade) vrfb-ems as a systemd service. Idempotent: run it again to upgrade.
#
#   sudo deploy/install.sh             install or upgrade, enable the unit (does not start it)
#   sudo deploy/install.sh --start     ... and (re)start the service
#   deploy/install.sh --dry-run        print what would be done, change nothing
#   sudo deploy/install.sh --uninstall [--purge]
#                                      stop, disable, remove the unit and the venv; --purge also
#                                      removes the configuration, the data and the user
#
# Layout: program in /opt/vrfb-ems/venv, configuration /etc/vrfb-ems/site.yaml (created from the
# reference-site example only if absent: an edited file is never overwritten), data /var/lib/vrfb-ems,
# unit /etc/systemd/system/vrfb-ems.service, user and group vrfb-ems.
# Environment: PYTHON (interpreter for the venv, default python3, 3.11 or newer).
set -euo pipefail

NAME=vrfb-ems
PREFIX=/opt/vrfb-ems
VENV=$PREFIX/venv
CONF_DIR=/etc/vrfb-ems
CONF=$CONF_DIR/site.yaml
DATA_DIR=/var/lib/vrfb-ems
UNIT_DIR=/etc/systemd/system
UNIT=$NAME.service
PYTHON=${PYTHON:-python3}
SOURCE=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)

DRY_RUN=0
START=0
UNINSTALL=0
PURGE=0

usage() {
    sed -n '2,14p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
}

for arg in "$@"; do
    case $arg in
        --dry-run) DRY_RUN=1 ;;
        --start) START=1 ;;
        --uninstall) UNINSTALL=1 ;;
        --purge) PURGE=1 ;;
        -h | --help) usage; exit 0 ;;
        *) echo "install.sh: unknown option $arg (see --help)" >&2; exit 2 ;;
    esac
done
if [[ $PURGE == 1 && $UNINSTALL == 0 ]]; then
    echo "install.sh: --purge goes with --uninstall" >&2
    exit 2
fi

# Every change goes through run: printed, and executed unless --dry-run.
run() {
    echo "+ $*"
    if [[ $DRY_RUN == 0 ]]; then
        "$@"
    fi
}
note() { echo "= $*"; }
die() { echo "install.sh: $*" >&2; exit 1; }

if [[ $DRY_RUN == 0 && $(id -u) != 0 ]]; then
    die "run as root (or with --dry-run to see the steps)"
fi
have_systemd() { [[ -d /run/systemd/system ]]; }

uninstall() {
    if have_systemd; then
        run systemctl disable --now "$UNIT" || true
    fi
    run rm -f "$UNIT_DIR/$UNIT"
    if have_systemd; then run systemctl daemon-reload; fi
    run rm -rf "$VENV"
    run rmdir --ignore-fail-on-non-empty "$PREFIX"
    if [[ $PURGE == 1 ]]; then
        run rm -rf "$CONF_DIR" "$DATA_DIR" "/var/cache/$NAME"
        if getent passwd "$NAME" >/dev/null; then run userdel "$NAME"; fi
        if getent group "$NAME" >/dev/null; then run groupdel "$NAME"; fi
    else
        note "kept $CONF_DIR and $DATA_DIR (telemetry); --purge removes them"
    fi
}

if [[ $UNINSTALL == 1 ]]; then
    uninstall
    exit 0
fi

# --- checks before changing anything
[[ -f $SOURCE/pyproject.toml ]] || die "no pyproject.toml in $SOURCE: run the script from a source tree"
[[ -f $SOURCE/deploy/$UNIT ]] || die "missing $SOURCE/deploy/$UNIT"
command -v "$PYTHON" >/dev/null || die "$PYTHON not found; set PYTHON=/path/to/python3.11"
"$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' \
    || die "$PYTHON is $("$PYTHON" -V 2>&1); vrfb-ems needs Python 3.11 or newer"
"$PYTHON" -c 'import venv, ensurepip' 2>/dev/null \
    || die "$PYTHON has no venv/ensurepip (Debian/Ubuntu: apt install python3-venv)"

# --- user and group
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

# --- program: a venv of its own, upgraded in place
if [[ -x $VENV/bin/python ]]; then
    note "venv $VENV exists (upgraded in place)"
else
    run install -d -m 0755 "$PREFIX"
    run "$PYTHON" -m venv "$VENV"
fi
run "$VENV/bin/python" -m pip install --quiet --upgrade pip
run "$VENV/bin/python" -m pip install --quiet --upgrade "$SOURCE"

# --- configuration: created once, never overwritten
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
run "$VENV/bin/vrfb-ems" check-config "$CONF"

# --- data folder (systemd's StateDirectory= also creates it; here for a first manual run)
run install -d -m 0750 -o "$NAME" -g "$NAME" "$DATA_DIR"

# --- the unit
run install -m 0644 "$SOURCE/deploy/$UNIT" "$UNIT_DIR/$UNIT"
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

if [[ $DRY_RUN == 1 ]]; then
    echo
    echo "dry run: nothing was changed"
    exit 0
fi
cat <<EOF

vrfb-ems is installed.
  configure the devices and setpoints:  $CONF   (then: $VENV/bin/vrfb-ems check-config $CONF)
  start:                                 systemctl start $NAME
  status and logs:                       systemctl status $NAME; journalctl -u $NAME -f
  metrics and health:                    curl http://127.0.0.1:9108/metrics; curl http://127.0.0.1:9108/healthz
  the live page, the state in force:     http://127.0.0.1:9108/ ; $VENV/bin/vrfb-ems status --config $CONF
EOF
