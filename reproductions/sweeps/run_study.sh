#!/usr/bin/env bash
# The sensitivity study of docs/sensitivity.md: every sweep, in the order it was run (seed 0,
# two workers on a 2-core machine). Rerunning skips the points already in each folder.
set -euo pipefail
S="${HYSTERETIC_TORCHRL:-hysteretic-torchrl} sweep"
OUT="${1:-reproductions/sweeps}"
W="--workers 2 --no-progress"

# (alpha, beta) maps of the hysteretic learner
$S matrix --learners hysteretic --trials 500 $W --out "$OUT/matrix_alpha_beta" \
  --grid alpha=0.05,0.1,0.2,0.4,0.8 --grid beta=0,0.001,0.01,0.05,0.1,0.2
$S fig4 --learners hysteretic --runs 5 --steps 1000000 $W --out "$OUT/fig4_alpha_beta" \
  --grid alpha=0.05,0.1,0.2,0.4 --grid beta=0.001,0.01,0.03,0.1
$S fig6 --learners hysteretic --runs 3 --steps 2000000 $W --out "$OUT/fig6_alpha_beta" \
  --grid initial_q=0,10 --grid alpha=0.1,0.3,0.6 --grid beta=0.01,0.03,0.1,0.3 --axes alpha,beta
$S fig2 --learners hysteretic --runs 3 --trials 1000 $W --out "$OUT/fig2_alpha_beta" \
  --grid alpha=0.3,0.6,0.9 --grid beta=0.01,0.1,0.3

# The readings the paper leaves unsaid, as axes
$S fig4 --learners centralized,decentralized,distributed,lauer_riedmiller,hysteretic --runs 5 \
  --steps 1000000 $W --out "$OUT/fig4_initial_q" --grid initial_q=0,10,40
$S fig6 --learners decentralized,distributed,lauer_riedmiller,hysteretic --runs 3 \
  --steps 2000000 $W --out "$OUT/fig6_readings" --grid collisions=blocked,penalized \
  --grid initial_q=0,10 --axes initial_q
