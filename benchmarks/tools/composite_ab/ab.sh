#!/usr/bin/env bash
# A/B of render_cpu.cpp versions with the standalone harness (no torch rebuilds, no Python
# between calls). Usage, from the repository root:
#   bash benchmarks/tools/composite_ab/ab.sh ROUNDS THREADS OLD.cpp NEW.cpp [...]
# e.g. OLD.cpp from `git show <commit>:gsffkit/engine/csrc/render_cpu.cpp > old.cpp`;
# when the header changed too, put that commit's render_cpu.h in OLD.cpp's folder.
# Each round runs every version once (40 forward+backward calls, single-threaded runs pinned
# to CPU 1); prints, per version, the median over rounds of each run's minimum forward and
# backward compositing time. T_MIN=0 in the environment makes every entry count (no stops);
# FEATURES=16 renders 16 feature channels too (the backward time then includes their pass).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
usage() {
  echo "usage: bash benchmarks/tools/composite_ab/ab.sh ROUNDS THREADS OLD.cpp [NEW.cpp ...]"
  echo "  (env: AB_WORK=folder for the scene and binaries, T_MIN=0, FEATURES=16; see this script's header)"
}
case "${1:-}" in -h|--help) usage; exit 0 ;; esac
[ $# -ge 3 ] || { usage >&2; exit 2; }
rounds=$1; threads=$2; shift 2
work="${AB_WORK:-/tmp/gsff_composite_ab}"
mkdir -p "$work"
work="$(cd "$work" && pwd)"
[ -f "$work/scene.bin" ] || (cd "$root" && .venv/bin/python -m benchmarks.tools.composite_ab.dump_scene 30000 320 240 \
  "$work/scene.bin")
# The instruction set of the package's build (gsffkit/engine/native.py): GSFFKIT_CPU_ISA, else
# the best level /proc/cpuinfo lists.
isa="${GSFFKIT_CPU_ISA:-$(cd "$root" && .venv/bin/python -c 'from gsffkit.engine import native; print(native.build_info()["isa"])')}"
case "$isa" in
  avx512) isa_flags="-mavx512f -mavx512vl -mavx512bw -mavx512dq -mavx2 -mfma" ;;
  avx2) isa_flags="-mavx2 -mfma" ;;
  base) isa_flags="" ;;
  *) echo "unknown GSFFKIT_CPU_ISA=$isa (avx512 | avx2 | base)" >&2; exit 2 ;;
esac
echo "instruction set: $isa" >&2
flags="-O3 -fopenmp -ffp-contract=off -fno-math-errno -Wno-psabi $isa_flags"
bins=()
for src in "$@"; do
  b="$work/$(basename "$src" .cpp)"
  # A render_cpu.h beside a version's .cpp is that version's header (for the harness too).
  g++ $flags -I"$(cd "$(dirname "$src")" && pwd)" -I"$root/gsffkit/engine/csrc" -o "$b" "$here/harness.cpp" "$src"
  bins+=("$b")
done
for _ in $(seq "$rounds"); do
  for b in "${bins[@]}"; do
    if [ "$threads" = 1 ]; then out=$(taskset -c 1 "$b" "$work/scene.bin" 1 40 "${T_MIN:-1e-4}" "${FEATURES:-0}")
    else out=$("$b" "$work/scene.bin" "$threads" 40 "${T_MIN:-1e-4}" "${FEATURES:-0}"); fi
    echo "$(basename "$b") $(echo "$out" | awk '{print $3, $9}')"
  done
done | python3 -c "
import collections, statistics, sys
fwd, bwd = collections.defaultdict(list), collections.defaultdict(list)
for line in sys.stdin:
    name, f, b = line.split()
    fwd[name].append(float(f)); bwd[name].append(float(b))
for name in fwd:
    print(f'{name:24s} forward composite {statistics.median(fwd[name]):.3f} ms (runs {min(fwd[name]):.3f}-{max(fwd[name]):.3f})  backward {statistics.median(bwd[name]):.3f} ms')
"
