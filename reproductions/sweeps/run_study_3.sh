#!/usr/bin/env bash
# Run beside run_study_2.sh: the distributed learner as the alpha = 1 max rule (no policy
# table) with Sec. V-B's collisions, to 1e7 steps (the paper's distributed: 0 until ~5e6, ~22
# at 1e7, peak ~43).
set -euo pipefail
S="${HYSTERETIC_TORCHRL:-hysteretic-torchrl} sweep"
OUT="${1:-reproductions/sweeps}"
$S fig6 --learners distributed --collisions penalized --runs 3 --steps 10000000 --no-progress \
  --out "$OUT/fig6_distributed_alpha1" --grid alpha=0.3,1 --axes alpha
# The best Fig. 6 cell (fig6_alpha_beta, fig6_best_rates) to 1e7 steps with the paper's three
# learners: does the decentralized learner still fail there, as the paper says?
${HYSTERETIC_TORCHRL:-hysteretic-torchrl} reproduce fig6 --alpha 0.6 --beta 0.1 --initial-q 10 \
  --runs 5 --steps 10000000 --no-progress --out reproductions/fig6_runs5_steps1e7_alpha06_beta01_initq10
