#!/usr/bin/env bash
# The fusion benchmarks on CUDA at KITTI size (384x1280) with the paper-width networks, in under
# five minutes on one modern GPU. Goal (issue 11): >= 150 fps for full-width DispNetC with the gyro
# prior in filter mode on one H100 (the paper reports 50.6 fps): that is "none fps" x "latent filter x".
#   bash benchmarks/gpu.sh            (record the card's name, printed in the first line, with every figure)
set -euo pipefail
cd "$(dirname "$0")/.."
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python benchmarks/fusion_overhead.py --device cuda --sizes 384x1280 --widths 1.0 --frames 60 --batch-size 8 \
    --psmnet-width 1.0 --psmnet-maxdisp 192 --psmnet-frames 12 --repeats 3 --memory-frames 20,200
# the standard RAFT-Stereo (random weights: speed only) at 32 iterations, plain and fused; then the default
# filter at 8 and 32 iterations, cold and warm-started from the previous frame's result (--warm-start state)
python benchmarks/fusion_overhead.py --device cuda --sizes 384x1280 --widths "" --no-psmnet --build raft-stereo \
    --build-frames 24 --batch-size 4 --repeats 2 --memory-frames "" --warm-iters 8,32
python -m pytest -q tests/fusion tests/models -k cuda
