#!/usr/bin/env bash
# One command: indoor-geonet's bench and the PyTorch reference on the same cases, then the
# comparison table. See bench/reference/README.md.
set -euo pipefail

usage() {
  cat <<'EOF'
Usage: bench/reference/run.sh [--cases a,b] [--iterations N] [--rounds R] [--threads T] [--out DIR] [--data DIR] [--check]

Times the cases of `indoor-geonet bench` and of the PyTorch reference (bench/reference/bench.py)
with the same cases, iterations and threads, and prints ours/PyTorch as a Markdown table.

This script builds nothing: run `cargo build --release` first, or point INDOOR_GEONET at a
built binary (default: target/release/indoor-geonet, relative to the repository root).

  --cases a,b      cases to run (default: all cases of `indoor-geonet bench`, and data_loading)
  --iterations N   timed iterations per case after one warm-up; the median is reported (default 3)
  --rounds R       R interleaved rounds (default 1: all of ours, then all of PyTorch's): each case
                   runs ours then PyTorch's in odd rounds, PyTorch's then ours in even ones, so both
                   sides see the same drift in the machine's speed; the table gives each side's
                   median over the rounds, the median of the per-round ratios and their range
  --threads T      worker threads: RAYON_NUM_THREADS for ours, torch.set_num_threads for PyTorch (default 2)
  --out DIR        where ours.json, reference.json and compare.md go (default bench/reference/results)
  --data DIR       a prepared snippet dataset (indoor-geonet prepare) for the data_loading case
                   (default: the synthetic corridor src/bench.rs uses, written once to <out>/data)
  --check          also run the full equality check (checkpoints, predict, odometry, warp, one training step)

The PyTorch environment is bench/reference/.venv (created on first use with
`pip install torch numpy safetensors pillow`, several GB; REFERENCE_VENV=DIR uses another).
Before timing, the parameter counts and layer shapes of both implementations are compared
(check_equal.py --counts-only); a mismatch aborts.
EOF
}

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
CASES=""
ITERATIONS=3
ROUNDS=1
THREADS=2
OUT="$HERE/results"
DATA=""
CHECK=0
while [ $# -gt 0 ]; do
  case "$1" in
    --cases) CASES=$(echo "$2" | tr -d ' '); shift 2 ;;
    --iterations) ITERATIONS=$2; shift 2 ;;
    --rounds) ROUNDS=$2; shift 2 ;;
    --threads) THREADS=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    --data) DATA=$2; shift 2 ;;
    --check) CHECK=1; shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "run.sh: unknown argument $1" >&2; usage >&2; exit 2 ;;
  esac
done

case "$ROUNDS" in ''|*[!0-9]*|0) echo "run.sh: --rounds needs a positive integer, got '$ROUNDS'" >&2; exit 2 ;; esac

BIN=${INDOOR_GEONET:-target/release/indoor-geonet}
case "$BIN" in /*) ;; *) BIN="$ROOT/$BIN" ;; esac
if [ ! -x "$BIN" ]; then
  echo "run.sh: no indoor-geonet binary at $BIN: run \`cargo build --release\` first (or set INDOOR_GEONET)" >&2
  exit 1
fi
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
if [ -n "$DATA" ]; then DATA=$(cd "$DATA" && pwd); fi

# The PyTorch environment.
VENV=${REFERENCE_VENV:-$HERE/.venv}
PY="$VENV/bin/python"
if [ ! -x "$PY" ] || ! "$PY" -c "import torch, numpy, safetensors, PIL" 2>/dev/null; then
  echo "creating the PyTorch environment in $VENV (pip install torch numpy safetensors pillow) ..." >&2
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --upgrade pip
  "$VENV/bin/pip" install --quiet torch numpy safetensors pillow
fi

cd "$ROOT"

# Same networks? (parameter counts and every layer's shape and count, several configurations)
if ! "$PY" "$HERE/check_equal.py" --bin "$BIN" --counts-only; then
  echo "run.sh: the PyTorch reference and indoor-geonet disagree on the networks: aborting" >&2
  exit 1
fi
if [ "$CHECK" = 1 ]; then
  "$PY" "$HERE/check_equal.py" --bin "$BIN"
fi

# The cases: what was asked, else the Rust list (read from its own error message for an
# unknown case, so that new cases are picked up), plus data_loading. Ours runs
# only the cases it knows (the table shows "-" for the others).
KNOWN=$("$BIN" bench --iterations 1 --cases __list__ 2>&1 | sed -n 's/.*expected one of \(.*\)$/\1/p' | tr -d ' ' | tail -n 1 || true)
if [ -z "$KNOWN" ]; then
  KNOWN="depth_infer_resnet50_b1,depth_infer_resnet50_b4,depth_infer_tiny_b1,depth_infer_tiny_b4,loss_layer_fwd_bwd,train_step_resnet50_n5_b4,train_step_tiny_n3_b4"
fi
if [ -z "$CASES" ]; then
  # The multi-device case needs `indoor-geonet bench --devices` (and PyTorch has none).
  CASES=$(echo "$KNOWN" | tr ',' '\n' | grep -v '_multi$' | paste -sd, -)
  # Without AMX, PyTorch's autocast emulates bf16 convolutions (30-90x slower than f32,
  # a ResNet-50 training step for minutes): the bf16 training cases only where asked.
  if ! grep -qw amx_bf16 /proc/cpuinfo 2>/dev/null; then
    CASES=$(echo "$CASES" | tr ',' '\n' | grep -v '^train_step_.*_bf16$' | paste -sd, -)
    echo "run.sh: no AMX: the bf16 training cases are left out unless named in --cases" >&2
  fi
  case ",$CASES," in *,data_loading,*) ;; *) CASES="$CASES,data_loading" ;; esac
fi
OURS_CASES=$(echo "$CASES" | tr ',' '\n' | grep -Fx -f <(echo "$KNOWN" | tr ',' '\n') | paste -sd, - || true)
SKIPPED=$(echo "$CASES" | tr ',' '\n' | grep -vFx -f <(echo "$KNOWN" | tr ',' '\n') | paste -sd, - || true)
if [ -n "$SKIPPED" ]; then echo "run.sh: indoor-geonet bench has no case(s) $SKIPPED: PyTorch only" >&2; fi

# data_loading reads a prepared dataset; without --data, both sides read the one that
# src/bench.rs makes by default (a 60-frame synthetic corridor, 5-frame snippets at
# 144x256, no val split), written once to $OUT/data.
case ",$CASES," in
  *,data_loading,*)
    if [ -z "$DATA" ]; then
      DATA="$OUT/data/prepared"
      if [ ! -f "$DATA/train.txt" ]; then
        rm -rf "$OUT/data"
        "$BIN" synth --out "$OUT/data/corridor" --frames 60 --width 256 --height 144 >/dev/null
        "$BIN" prepare --input "$OUT/data/corridor" --out "$DATA" --snippet-len 5 --val-fraction 0 >/dev/null
      fi
    fi ;;
esac
OURS_DATA=()
if [ -n "$DATA" ] && "$BIN" bench --help 2>&1 | grep -q -- '--data'; then OURS_DATA=(--data "$DATA"); fi
REF_DATA=()
if [ -n "$DATA" ]; then REF_DATA=(--data "$DATA"); fi

busy() { pgrep -x rustc >/dev/null 2>&1 || pgrep -x cargo >/dev/null 2>&1; }
NOTE=""
if busy; then
  echo "run.sh: warning: cargo/rustc is running: the timings will be taken under load" >&2
  NOTE="Measured while cargo/rustc was running (under load)."
fi

ours() { # ours CASES OUT
  if [ -n "$1" ]; then
    RAYON_NUM_THREADS=$THREADS "$BIN" bench --iterations "$ITERATIONS" --cases "$1" "${OURS_DATA[@]}" --out "$2"
  else
    echo "[]" > "$2"
  fi
}
theirs() { # theirs CASES OUT
  "$PY" "$HERE/bench.py" --iterations "$ITERATIONS" --threads "$THREADS" --cases "$1" "${REF_DATA[@]}" --out "$2"
}
if [ "$ROUNDS" = 1 ]; then
  echo "== indoor-geonet bench ($BIN), RAYON_NUM_THREADS=$THREADS, cases $OURS_CASES" >&2
  ours "$OURS_CASES" "$OUT/ours.json"
  echo "== PyTorch reference, $THREADS threads" >&2
  theirs "$CASES" "$OUT/reference.json"
else
  # Interleaved: per round and case, both sides back to back (the order alternating by
  # round), each result tagged with its round; merged into ours.json / reference.json.
  rm -rf "$OUT/rounds" && mkdir -p "$OUT/rounds"
  for r in $(seq 1 "$ROUNDS"); do
    for c in $(echo "$CASES" | tr ',' ' '); do
      mine=$(echo "$OURS_CASES" | tr ',' '\n' | grep -Fx "$c" || true)
      echo "== round $r/$ROUNDS, $c" >&2
      if [ $((r % 2)) = 1 ]; then
        ours "$mine" "$OUT/rounds/ours-$r-$c.json"; theirs "$c" "$OUT/rounds/reference-$r-$c.json"
      else
        theirs "$c" "$OUT/rounds/reference-$r-$c.json"; ours "$mine" "$OUT/rounds/ours-$r-$c.json"
      fi
    done
  done
  "$PY" - "$OUT" "$ROUNDS" "$CASES" <<'PYEOF'
import json, os, sys
out, rounds, cases = sys.argv[1], int(sys.argv[2]), sys.argv[3].split(",")
for side in ("ours", "reference"):
    merged = []
    for r in range(1, rounds + 1):
        for c in cases:
            path = os.path.join(out, "rounds", f"{side}-{r}-{c}.json")
            for rec in (json.load(open(path)) if os.path.exists(path) else []):
                merged.append(dict(rec, round=r))
    json.dump(merged, open(os.path.join(out, f"{side}.json"), "w"), indent=2)
PYEOF
fi
if [ -z "$NOTE" ] && busy; then NOTE="cargo/rustc started while the benches ran (some cases under load)."; fi

echo >&2
"$PY" "$HERE/compare.py" "$OUT/ours.json" "$OUT/reference.json" --out "$OUT/compare.md" ${NOTE:+--note "$NOTE"}
echo "(written to $OUT/compare.md)" >&2
