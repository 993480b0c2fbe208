#!/bin/sh
# Creates tests/smtp/.venv with the loopback SMTP server's packages (aiosmtpd, trustme).
# Idempotent: an existing venv that imports both is kept. tests/smtp_support/mod.rs runs this itself.
set -eu
cd "$(dirname "$0")"
if [ -x .venv/bin/python ] && .venv/bin/python -c 'import aiosmtpd, trustme' 2>/dev/null; then
    exit 0
fi
# Build beside the final place and rename, so a concurrent or interrupted run never leaves a
# half-made venv where the tests look for one.
tmp=".venv.tmp.$$"
rm -rf "$tmp"
trap 'rm -rf "$tmp"' EXIT
python3 -m venv "$tmp"
"$tmp/bin/pip" install --quiet --disable-pip-version-check -r requirements.txt
rm -rf .venv
mv "$tmp" .venv
# The venv's scripts hold their absolute path; python itself does not need them.
.venv/bin/python -c 'import aiosmtpd, trustme'
