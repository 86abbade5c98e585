#!/usr/bin/env bash
# Runs the tests that assert what a model learned (tests/diagnose.rs and tests/train.rs,
# or the test binaries named as arguments) once per seed, through
# INDOOR_GEONET_TEST_SEED. A CI machine whose CPU takes other SIMD paths (AVX-512
# against AVX2) rounds differently and so trains like another seed: these tests must
# pass on every seed here before their thresholds are trusted there.
# Usage: [SEEDS="0 1 2 3 4 5"] scripts/seed-sweep.sh [test-binary ...]
set -uo pipefail
cd "$(dirname "$0")/.."
seeds="${SEEDS:-0 1 2 3 4 5}"
binaries=("$@")
[ ${#binaries[@]} -gt 0 ] || binaries=(diagnose train)
args=()
for b in "${binaries[@]}"; do args+=(--test "$b"); done
log="$(mktemp)"
failed=()
for seed in $seeds; do
    if INDOOR_GEONET_TEST_SEED="$seed" cargo test --release --locked "${args[@]}" >"$log" 2>&1; then
        echo "seed $seed: ok"
    else
        echo "seed $seed: FAILED"
        grep -E '^test .*FAILED|panicked at|^[a-z].*ratio|last / first|abs_rel|ATE|rotation error' "$log" | sed 's/^/    /'
        failed+=("$seed")
    fi
done
rm -f "$log"
if [ ${#failed[@]} -gt 0 ]; then
    echo "failed on seeds: ${failed[*]}"
    exit 1
fi
echo "every seed passed: $seeds"
