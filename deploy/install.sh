#!/bin/sh
# Installs damwatch: the binary, the systemd units (the daemon, and the daily database backup
# with its timer), the sysusers.d and tmpfiles.d snippets, the example configuration, the
# guides, and the directories.
#
# Usage: deploy/install.sh [--binary PATH] [--help]
#
# Environment:
#   DESTDIR  staging root (default: empty = the live system). With DESTDIR set, nothing outside
#            DESTDIR is touched: no user is created, no systemctl or systemd-* tool is run, no
#            ownership is changed (packaging does that at install time).
#   PREFIX   prefix of the binary and the docs (default /usr). The unit (/lib/systemd/system),
#            the sysusers.d/tmpfiles.d snippets (/usr/lib) and /etc, /var, /srv stay where
#            systemd looks for them; the unit's ExecStart= follows PREFIX.
#
# Running it twice gives the same tree. /etc/damwatch/damwatch.toml is installed from
# config/damwatch.example.toml only when it does not exist yet: an existing configuration is
# never overwritten. The example is always installed as $PREFIX/share/doc/damwatch/.
#
# The service is neither enabled nor started: configure it first (see the printed next steps).

set -eu
# Intermediate folders made by mkdir -p get 0755 whatever the caller's umask, so that two runs
# (or two people) produce the same tree.
umask 022

prog=install.sh
die() {
    printf '%s: %s\n' "$prog" "$*" >&2
    exit 1
}
say() {
    printf '%s: %s\n' "$prog" "$*"
}

# The repository root is the parent of this script's folder; every source is found from there,
# whatever the current directory.
here=$(CDPATH='' cd -- "$(dirname -- "$0")" && pwd) || die "cannot find the script's folder"
root=$(dirname -- "$here")

binary=$root/target/release/damwatch
while [ $# -gt 0 ]; do
    case $1 in
    --binary)
        [ $# -ge 2 ] || die "--binary needs a path"
        binary=$2
        shift 2
        ;;
    --binary=*)
        binary=${1#--binary=}
        shift
        ;;
    -h | --help)
        sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'
        exit 0
        ;;
    *)
        die "unknown argument '$1' (see --help)"
        ;;
    esac
done

DESTDIR=${DESTDIR:-}
PREFIX=${PREFIX:-/usr}
case $PREFIX in
/*) ;;
*) die "PREFIX must be an absolute path, got '$PREFIX'" ;;
esac
case $PREFIX in
*'|'* | *' '*) die "PREFIX must not contain '|' or spaces, got '$PREFIX'" ;;
esac
# Without its trailing slash, so that paths read /usr/bin, not /usr//bin (PREFIX=/ becomes
# empty: /bin).
PREFIX=${PREFIX%/}

unit_src=$here/damwatch.service
backup_src=$here/damwatch-backup.service
down_src=$here/damwatch-down.service
timer_src=$here/damwatch-backup.timer
sysusers_src=$here/damwatch.sysusers
tmpfiles_src=$here/damwatch.tmpfiles
example_src=$root/config/damwatch.example.toml

# Check every source before changing anything, so a failed run leaves no half-installed tree.
[ -f "$binary" ] || die "binary not found: $binary (build it with 'cargo build --release', or pass --binary PATH)"
[ -x "$binary" ] || die "binary is not executable: $binary"
for f in "$unit_src" "$backup_src" "$down_src" "$timer_src" "$sysusers_src" "$tmpfiles_src"; do
    [ -f "$f" ] || die "missing $f: run this script from a complete damwatch source tree"
done
[ -f "$example_src" ] || die "missing $example_src: the example configuration (config/damwatch.example.toml of the source tree) is needed for /etc/damwatch/damwatch.toml and its copy in the docs; nothing was installed"

bindir=$PREFIX/bin
docdir=$PREFIX/share/doc/damwatch
unitdir=/lib/systemd/system
sysusersdir=/usr/lib/sysusers.d
tmpfilesdir=/usr/lib/tmpfiles.d
confdir=/etc/damwatch

# mkdir_mode DIR MODE: creates DIR (and parents) under DESTDIR and sets its mode explicitly, so
# the result does not depend on the caller's umask.
mkdir_mode() {
    mkdir -p -- "$DESTDIR$1"
    chmod "$2" -- "$DESTDIR$1"
}

# install_file SRC DEST MODE: copies through a temporary file in the destination folder and
# renames it into place, so a running binary is replaced atomically (no "text file busy") and
# an interrupted copy never leaves a truncated file under the real name.
install_file() {
    dest=$DESTDIR$2
    mkdir -p -- "$(dirname -- "$dest")"
    tmp=$(dirname -- "$dest")/.$(basename -- "$dest").install-tmp
    rm -f -- "$tmp"
    cp -- "$1" "$tmp"
    chmod "$3" -- "$tmp"
    mv -f -- "$tmp" "$dest"
}

# The units name /usr/bin/damwatch and /usr/share/doc/damwatch; follow PREFIX.
unit_tmp=$(mktemp "${TMPDIR:-/tmp}/damwatch-unit.XXXXXX")
backup_tmp=$(mktemp "${TMPDIR:-/tmp}/damwatch-backup.XXXXXX")
down_tmp=$(mktemp "${TMPDIR:-/tmp}/damwatch-down.XXXXXX")
trap 'rm -f -- "$unit_tmp" "$backup_tmp" "$down_tmp"' EXIT
sed -e "s|/usr/bin/damwatch|$bindir/damwatch|g" \
    -e "s|/usr/share/doc/damwatch|$docdir|g" "$unit_src" >"$unit_tmp"
sed -e "s|/usr/bin/damwatch|$bindir/damwatch|g" \
    -e "s|/usr/share/doc/damwatch|$docdir|g" "$backup_src" >"$backup_tmp"
sed -e "s|/usr/bin/damwatch|$bindir/damwatch|g" \
    -e "s|/usr/share/doc/damwatch|$docdir|g" "$down_src" >"$down_tmp"

say "installing into ${DESTDIR:-/} (PREFIX=${PREFIX:-/})"
install_file "$binary" "$bindir/damwatch" 0755
install_file "$unit_tmp" "$unitdir/damwatch.service" 0644
install_file "$backup_tmp" "$unitdir/damwatch-backup.service" 0644
install_file "$down_tmp" "$unitdir/damwatch-down.service" 0644
install_file "$timer_src" "$unitdir/damwatch-backup.timer" 0644
install_file "$sysusers_src" "$sysusersdir/damwatch.conf" 0644
install_file "$tmpfiles_src" "$tmpfilesdir/damwatch.conf" 0644
install_file "$example_src" "$docdir/damwatch.example.toml" 0644
for doc in "$root"/docs/*.md; do
    [ -f "$doc" ] || continue
    install_file "$doc" "$docdir/$(basename -- "$doc")" 0644
done

# Directories with the modes of deploy/damwatch.tmpfiles (ownership follows below, live only).
mkdir_mode "$confdir" 0750
mkdir_mode /var/lib/damwatch 0750
mkdir_mode /var/backups/damwatch 0750
mkdir_mode /srv/damwatch 2770

# The configuration: only if there is none. It holds no secret (the SMTP password is a separate
# file or credential); it is world-readable inside the 0750 root:damwatch folder, so only root
# and the damwatch group can reach it.
if [ -e "$DESTDIR$confdir/damwatch.toml" ]; then
    say "keeping the existing $confdir/damwatch.toml (not overwritten)"
else
    install_file "$example_src" "$confdir/damwatch.toml" 0644
    say "installed $confdir/damwatch.toml from the example: edit it before starting the service"
fi

if [ -n "$DESTDIR" ]; then
    say "DESTDIR is set: not creating the damwatch user, not setting ownership, not running systemctl;"
    say "on the target run: systemd-sysusers; systemd-tmpfiles --create $tmpfilesdir/damwatch.conf; systemctl daemon-reload"
    exit 0
fi

# Live system from here on.
if command -v systemd-sysusers >/dev/null 2>&1; then
    systemd-sysusers "$sysusersdir/damwatch.conf"
    say "damwatch user and group present (systemd-sysusers)"
else
    say "systemd-sysusers not found: skipping the damwatch user; create a system user and group 'damwatch' with home /var/lib/damwatch yourself"
fi

if command -v systemd-tmpfiles >/dev/null 2>&1 && getent group damwatch >/dev/null 2>&1; then
    # Owners and modes of /var/lib/damwatch, /srv/damwatch, /etc/damwatch and the empty
    # smtp-password placeholder that the unit's LoadCredential= needs.
    systemd-tmpfiles --create "$tmpfilesdir/damwatch.conf"
    say "directories set up (systemd-tmpfiles)"
elif getent group damwatch >/dev/null 2>&1; then
    chown damwatch:damwatch /var/lib/damwatch /var/backups/damwatch /srv/damwatch
    chmod 2770 /srv/damwatch
    chown root:damwatch "$confdir"
    if [ ! -e "$confdir/smtp-password" ]; then
        : >"$confdir/smtp-password"
    fi
    chown root:damwatch "$confdir/smtp-password"
    chmod 0640 "$confdir/smtp-password"
    say "systemd-tmpfiles not found: set the owners by hand"
else
    say "no damwatch group: directory owners not set (run systemd-tmpfiles --create $tmpfilesdir/damwatch.conf once the user exists)"
fi

if [ -d /run/systemd/system ] && command -v systemctl >/dev/null 2>&1; then
    systemctl daemon-reload
    say "systemd reloaded"
fi

cat <<EOF
$prog: done. Next steps:
  1. edit $confdir/damwatch.toml, then: damwatch check-config --config $confdir/damwatch.toml
  2. put the SMTP password into $confdir/smtp-password (if the server needs AUTH)
  3. add the scanner's upload account to the damwatch group: usermod -aG damwatch UPLOADER
  4. systemctl enable --now damwatch.service
  5. systemctl enable --now damwatch-backup.timer   (a daily checked copy in /var/backups/damwatch;
     copy that folder off the machine too)
EOF
