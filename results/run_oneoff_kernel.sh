#!/usr/bin/env bash
# The one-off kernel measurements quoted in BENCHMARKS.md, quiet machine, one thread; outputs
# beside each script in results/oneoff/. The profile also runs at 53a18a3 (before the fused
# kernel: zero-filled history buffers every generation), from a worktree of that commit:
#   git worktree add --detach /work/old53 53a18a3 && OLD=/work/old53 bash results/run_oneoff_kernel.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-$PWD/.venv/bin/python}
O=results/oneoff
ROOT=$PWD
$PY $O/fused_kernel_rate.py > $O/fused_kernel_rate.txt
$PY $O/kernel_two_threads.py > $O/kernel_two_threads.txt
$PY $O/whitening_gemm.py > $O/whitening_gemm.txt
$PY $O/profile_generation.py fused > $O/profile_generation_fused.txt 2>/dev/null
$PY $O/profile_generation.py torch > $O/profile_generation_torch.txt 2>/dev/null
if [ -n "${OLD:-}" ]; then
    (cd "$OLD" && PYTHONPATH="$OLD" $PY "$ROOT/$O/profile_generation.py" > "$ROOT/$O/profile_generation_53a18a3.txt" 2>/dev/null)
fi
