#!/usr/bin/env bash
# Refresh requirements.lock: every package of a clean install of deformpam[test,realsense,video] (the extras
# scripts/bootstrap.sh installs), pinned exactly.
# The bootstrap installs with `pip install -c requirements.lock`, so two fresh installs a month apart get
# the same versions. Run it after changing a dependency in pyproject.toml (`make lock`), then commit both.
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS=test,realsense,video  # the same as scripts/bootstrap.sh's

PYTHON=${PYTHON:-python3}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
echo "lock: a clean venv in $tmp (a full install: about 4 minutes)"
"$PYTHON" -m venv "$tmp/venv"
"$tmp/venv/bin/pip" install --quiet --disable-pip-version-check -e ".[$EXTRAS]" >"$tmp/pip.log" 2>&1 \
  || { tail -30 "$tmp/pip.log" >&2; echo "lock: the install failed; requirements.lock is unchanged" >&2; exit 1; }
{
  echo "# Every package of a clean install of deformpam[$EXTRAS], pinned: written by scripts/lock.sh"
  echo "# ($("$tmp/venv/bin/python" --version), $(uname -m)). The bootstrap installs against it (pip -c)."
  # torch's local label (+cpu) names the wheel the machine has; the pin itself stays torch==2.13.0.
  "$tmp/venv/bin/pip" freeze --exclude-editable --disable-pip-version-check | sed -E 's/^(torch==[^+]+)\+.*/\1/' | LC_ALL=C sort -f
} >requirements.lock.new
mv requirements.lock.new requirements.lock
echo "lock: wrote requirements.lock ($(grep -vc '^#' requirements.lock) packages)"
