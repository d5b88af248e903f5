#!/usr/bin/env bash
# Create or refresh .venv so that `make demo` and `make test` work on a fresh Debian machine.
# Every package is installed at the version requirements.lock pins (scripts/lock.sh refreshes it).
# The install is skipped when .venv/.stamp holds the hash of pyproject.toml and requirements.lock already.
set -euo pipefail

# Whether the dynamic linker knows libusb-1.0. ldconfig's whole listing is read first: with
# `ldconfig -p | grep -q` grep exits at the first match, ldconfig dies of SIGPIPE and, under
# pipefail, the pipe fails, so libusb looked missing now and then (issue 17).
have_libusb() {
  local ldconfig libs
  ldconfig=$(command -v ldconfig || echo /sbin/ldconfig)  # /sbin is not on every user's PATH
  libs=$("$ldconfig" -p 2>/dev/null) || return 1
  [[ $libs == *libusb-1.0.so.0* ]]
}

# pip's own output, condensed: one line per package it collects, one per stage after that. Every line
# also goes to the log ($1), which is what a failure shows.
pip_progress() {
  local log=$1 raw line n=0 pkgs
  : >"$log"
  while IFS= read -r raw || [[ -n $raw ]]; do
    printf '%s\n' "$raw" >>"$log"
    line=${raw#"${raw%%[![:space:]]*}"}  # pip indents its sub-steps
    case $line in
      "Collecting "*)
        n=$((n + 1))
        printf 'bootstrap:   %3d %s\n' "$n" "${line#Collecting }" ;;
      "Building editable for "* | "Building wheel for "*)
        printf 'bootstrap: %s\n' "${line%% (*}" ;;
      "Installing collected packages: "*)
        IFS=, read -ra pkgs <<<"${line#*: }"
        printf 'bootstrap: installing %d packages (unpacking torch and open3d takes the longest)\n' "${#pkgs[@]}" ;;
      "Successfully installed "*)
        read -ra pkgs <<<"${line#Successfully installed }"
        printf 'bootstrap: installed %d packages\n' "${#pkgs[@]}" ;;
    esac
  done
}

# Run pip ("$@", after the log's path) with its output condensed by pip_progress; returns pip's own exit
# status: under pipefail the pipe's status would do too, but PIPESTATUS says whose it is.
pip_condensed() {
  local log=$1
  shift
  "$@" 2>&1 | pip_progress "$log"
  return "${PIPESTATUS[0]}"
}

# Sourced (tests): define the functions only.
[[ "${BASH_SOURCE[0]}" == "$0" ]] || return 0

cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=.venv
STAMP="$VENV/.stamp"
# The extras installed with the package: the tests' tools, and pyrealsense2, whose software device the
# RealSense driver's tests drive, and PyAV, which the LeRobot export's video tests use (scripts/lock.sh pins
# the same set).
EXTRAS=test,realsense,video
want=$(cat pyproject.toml requirements.lock | sha256sum | cut -d' ' -f1)

# open3d's binary needs libusb-1.0 from the system (ImportError: libusb-1.0.so.0 otherwise).
if ! have_libusb; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "bootstrap: installing libusb-1.0-0 (needed by open3d)"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "bootstrap: WARNING libusb-1.0-0 is missing and I cannot apt-get it (not root); 'import open3d' will fail." >&2
    echo "bootstrap:         install it with: sudo apt-get install libusb-1.0-0" >&2
  fi
fi

# The viewer's real-browser test drives Debian's headless chromium (tests/console/viewer/test_browser.py):
# installed for `make test` (bootstrap.sh --test) only.
if [ "${1:-}" = "--test" ] && ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "bootstrap: installing chromium (for the viewer's browser test; about a minute)"
    { apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } \
      || echo "bootstrap: WARNING could not install chromium; the viewer's browser test will be skipped." >&2
  else
    echo "bootstrap: note: chromium is missing; the viewer's browser test will be skipped (sudo apt-get install chromium)." >&2
  fi
fi

if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ] && [ -x "$VENV/bin/python" ]; then
  exit 0
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "bootstrap: creating $VENV with $($PYTHON --version)"
  "$PYTHON" -m venv "$VENV"
fi
echo "bootstrap: installing deformpam and its dependencies into $VENV (first time: about 4 minutes;"
echo "bootstrap: 3 min 58 s measured on a 2-core machine)"
log="$VENV/pip-install.log"
# Unbuffered: pip's lines come as they happen, not in 8 KiB blocks at the end.
if ! pip_condensed "$log" env PYTHONUNBUFFERED=1 "$VENV/bin/pip" install --disable-pip-version-check -c requirements.lock -e ".[$EXTRAS]"; then
  grep -v 'is ignored: it is neither a file nor a directory' "$log" | tail -30 >&2
  echo "bootstrap: pip install failed; full log in $log" >&2
  exit 1
fi
echo "$want" > "$STAMP"
echo "bootstrap: done"
