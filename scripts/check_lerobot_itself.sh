#!/usr/bin/env bash
# Load a deformpam LeRobot export with LeRobot itself, in a throw-away virtual environment (issue 15).
#
#   scripts/check_lerobot_itself.sh [--keep] [DATASET_DIR]
#
# Without DATASET_DIR it records two short simulated rope sessions (guided: a0 + auxiliary actions;
# ranking: 4 candidates ranked by the lookahead oracle, with the shipped SL checkpoint) in a temporary
# store, exports them with `deformpam sessions export --format lerobot`, and loads that export.
#
# lerobot 0.4.4 pins torch<2.11, torchvision<0.26, torchcodec<0.11, which do not fit beside the project's
# torch 2.13.0, so `pip install lerobot` cannot be used. This builds a venv with torch 2.13.0 (a local wheel
# only: no other torch is ever resolved), lerobot 0.4.4 with --no-deps, and only the packages that
# `lerobot.datasets.lerobot_dataset` imports. That is outside lerobot's supported matrix: the script
# prints what `pip check` says is overridden or missing. It then runs scripts/check_lerobot_itself.py
# offline (HF_HUB_OFFLINE=1) in that venv. The venv (about 1.5 GB) is removed at the end unless --keep.
#
# Environment: DEFORMPAM_PY, the project's Python (default .venv/bin/python; the venv is built from its
# base interpreter, so the local cp311 wheels fit). Exit status: 0 it loads, 1 the check failed (LeRobot
# does not load the export: its error is printed), 2 refused: the packages cannot be installed here
# (no package index reachable, or no local torch 2.13.0 wheel: both found out before the venv is built).
set -euo pipefail

cd "$(dirname "$0")/.."
REPO=$PWD
LEROBOT=lerobot==0.4.4
TORCH=torch==2.13.0
# The one torchvision built against torch 2.13 (tried first; PyPI's build links CUDA torch).
TORCHVISION=torchvision==0.28.0
# What lerobot.datasets.lerobot_dataset imports, at versions inside lerobot 0.4.4's own ranges, except
# torch. Left out (not imported on the load path): torchcodec, torchvision (see above), opencv, wandb,
# rerun-sdk, gymnasium, pynput, pyserial, diffusers, cmake, einops, jsonlines, deepdiff, termcolor, imageio.
DEPS=(datasets==4.8.5 huggingface-hub==0.35.3 accelerate==1.16.0 draccus==0.10.0 av==15.1.0
      pandas==3.1.2 pyarrow==26.0.1 numpy==2.4.6 packaging==25.0 pillow==13.0.0)

KEEP=0
DATASET=
for arg in "$@"; do
  case $arg in
    --keep) KEEP=1 ;;
    -h | --help) sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -*) echo "check_lerobot_itself: unknown option $arg" >&2; exit 64 ;;
    *) [[ -z $DATASET ]] || { echo "check_lerobot_itself: one DATASET_DIR at most" >&2; exit 64; }
       DATASET=$(realpath "$arg") ;;
  esac
done
if [[ -n $DATASET && ! -f $DATASET/meta/info.json ]]; then
  echo "check_lerobot_itself: $DATASET has no meta/info.json: not a LeRobot export" >&2
  exit 64
fi

say() { printf 'check_lerobot_itself: %s\n' "$*"; }
refuse() {
  printf 'check_lerobot_itself: REFUSED: %s\n' "$1" >&2
  [[ -z ${2:-} || ! -f $2 ]] || { echo "--- last lines of $2:" >&2; grep -v 'is ignored: it is neither' "$2" | tail -n 8 >&2; }
  exit 2
}
now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

PROJECT_PY=${DEFORMPAM_PY:-$REPO/.venv/bin/python}
[[ -x $PROJECT_PY ]] || refuse "no project Python at $PROJECT_PY (make venv, or set DEFORMPAM_PY)"
BASE_PY=$("$PROJECT_PY" -c 'import sys; print(sys._base_executable)')

WORK=$(mktemp -d "${TMPDIR:-/tmp}/lerobot-check.XXXXXX")
if ((KEEP)); then
  trap 'say "kept $WORK"' EXIT
else
  trap 'rm -rf "$WORK"' EXIT
fi

# 1. Can packages be installed at all? lerobot is not on this machine's disk: fetching its wheel asks the
#    package index. Offline, this fails at once (or after one short time-out), before anything is built.
t=$(now)
if ! "$PROJECT_PY" -m pip download --no-deps --disable-pip-version-check --timeout 20 --retries 1 \
    -d "$WORK/wheels" "$LEROBOT" >"$WORK/pip-probe.log" 2>&1; then
  refuse "cannot fetch $LEROBOT from the package index (offline?): installing the packages is impossible here
  (this check installs lerobot and $((${#DEPS[@]})) packages it needs; with no index, pre-download their wheels and run
  with PIP_NO_INDEX=1 PIP_FIND_LINKS=DIR)" "$WORK/pip-probe.log"
fi

#    torch 2.13.0 comes from a local wheel only (--no-index: pip may not go looking for another torch,
#    which would be a CUDA build of gigabytes); a dry run finds it without installing anything.
if ! "$PROJECT_PY" -m pip install --dry-run --ignore-installed --no-index --no-deps --disable-pip-version-check \
    "$TORCH" >"$WORK/pip-torch-probe.log" 2>&1; then
  refuse "no local wheel of $TORCH (pip's find-links); this check does not let pip download a torch" \
    "$WORK/pip-torch-probe.log"
fi

# 2. The venv: torch, then torch's own small dependencies and lerobot's load path, then lerobot.
avail_kb=$(df --output=avail -k "$WORK" | tail -n 1)
((avail_kb > 3 * 1024 * 1024)) || refuse "$WORK has $((avail_kb / 1024)) MiB free; the venv needs about 1.5 GiB, 3 GiB asked"
VENV=$WORK/venv
"$BASE_PY" -m venv "$VENV"
VPY=$VENV/bin/python
PIP=("$VPY" -m pip install --disable-pip-version-check --timeout 60)
"${PIP[@]}" --no-index --no-deps "$TORCH" >"$WORK/pip-torch.log" 2>&1 \
  || refuse "could not install the local $TORCH wheel" "$WORK/pip-torch.log"
echo "$TORCH" >"$WORK/constraints.txt"  # every later install: torch stays the one installed
if ! "${PIP[@]}" -c "$WORK/constraints.txt" "$TORCH" "${DEPS[@]}" >"$WORK/pip-deps.log" 2>&1; then
  refuse "could not install lerobot's load-path dependencies (${DEPS[*]})" "$WORK/pip-deps.log"
fi
"${PIP[@]}" --no-index --no-deps "$WORK"/wheels/lerobot-*.whl >"$WORK/pip-lerobot.log" 2>&1 \
  || refuse "could not install the downloaded $LEROBOT wheel" "$WORK/pip-lerobot.log"

STANDIN=()
if "${PIP[@]}" --no-deps "$TORCHVISION" >"$WORK/pip-torchvision.log" 2>&1; then
  if tv_err=$(cd "$WORK" && "$VPY" -c 'import torchvision' 2>&1); then
    say "$TORCHVISION imports beside $TORCH"
  else
    say "$TORCHVISION does not import beside $TORCH: $(tail -n 1 <<<"$tv_err")"
    site=$("$VPY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
    missing=$(ldd "$site/torchvision/_C.so" 2>/dev/null | awk '/not found/ { print $1 }' \
      | while read -r lib; do [[ -e $site/torch/lib/$lib ]] || printf '%s ' "$lib"; done || true)
    say "  (its _C.so links ${missing:-nothing missing}, which this torch build does not ship); uninstalled, the check puts a stand-in in sys.modules"
    "$VPY" -m pip uninstall -y -q torchvision >/dev/null 2>&1
    STANDIN=(--torchvision-standin)
  fi
else
  say "$TORCHVISION could not be installed ($(grep -v 'is ignored' "$WORK/pip-torchvision.log" | tail -n 1)); the check puts a stand-in in sys.modules"
  STANDIN=(--torchvision-standin)
fi
build_s=$(since "$t")
say "venv built in ${build_s} s: $("$VPY" -m pip list --format=freeze 2>/dev/null \
  | grep -i -E '^(lerobot|torch|torchvision|datasets|huggingface.hub|pandas|pyarrow|av|accelerate|draccus|numpy|pillow)==' | tr '\n' ' ')"
say "outside lerobot 0.4.4's supported matrix (pip check):"
"$VPY" -m pip check 2>/dev/null | sed 's/^/    /' || true

# 3. A fresh export, unless one was given.
export_s=-
EXPECT=()
if [[ -z $DATASET ]]; then
  t=$(now)
  run() { (cd "$REPO" && PYTHONPATH=$REPO OMP_NUM_THREADS=1 "$PROJECT_PY" -m console.cli "$@"); }
  run run --task rope --mode guided --headless --trials 1 --steps 3 --sessions "$WORK/sessions" \
    >"$WORK/record.log" 2>&1 || { tail -n 20 "$WORK/record.log"; exit 1; }
  run run --task rope --mode ranking --headless --trials 1 --steps 2 -n 4 \
    --policy policy/checkpoints/rope/sl --threads 1 --sessions "$WORK/sessions" \
    >>"$WORK/record.log" 2>&1 || { tail -n 20 "$WORK/record.log"; exit 1; }
  DATASET=$WORK/export
  run sessions export --format lerobot --task rope --sessions "$WORK/sessions" "$DATASET" \
    >>"$WORK/record.log" 2>&1 || { tail -n 20 "$WORK/record.log"; exit 1; }
  export_s=$(since "$t")
  say "recorded a guided (3 steps) and a ranking (2 steps, 4 candidates) rope session and exported them in ${export_s} s"
  EXPECT=(--expect-labels)
fi

# 4. Load it with LeRobot, offline, with the Hugging Face caches inside $WORK.
t=$(now)
if ! (cd "$WORK" && env -u PYTHONPATH HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 HF_HOME="$WORK/hf" \
    HF_LEROBOT_HOME="$WORK/hf/lerobot" OMP_NUM_THREADS=1 "$VPY" "$REPO/scripts/check_lerobot_itself.py" \
    "$DATASET" "${STANDIN[@]}" "${EXPECT[@]}" --json "$WORK/summary.json" >"$WORK/load.log" 2>&1); then
  grep -v "torchcodec' is not available" "$WORK/load.log" | tail -n 30
  say "FAILED: LeRobotDataset did not load $DATASET as its meta/info.json describes (above)"
  exit 1
fi
load_s=$(since "$t")
grep -v "torchcodec' is not available" "$WORK/load.log"
say "timings: venv build ${build_s} s, record + export ${export_s} s, load check ${load_s} s (one process: imports, 4 LeRobotDataset loads, every frame)"
