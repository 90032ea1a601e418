#!/usr/bin/env bash
# Second round of docs/sensitivity.md (after run_study.sh): more readings, then the full Table II
# protocol over an 8 x 8 (alpha, beta) grid (the speed target of a sweep). Two chains of one
# worker each run side by side, then the Table II map on two workers.
set -euo pipefail
S="${HYSTERETIC_TORCHRL:-hysteretic-torchrl} sweep"
OUT="${1:-reproductions/sweeps}"
Q="--no-progress"

(
  $S fig6 --learners decentralized,distributed,lauer_riedmiller,hysteretic --runs 3 \
    --steps 2000000 $Q --out "$OUT/fig6_teammate_order" --teammate-order sorted \
    --grid initial_q=0,10 --axes initial_q
) &
(
  # The best cell of fig6_alpha_beta (Q0 = 10) with the paper's three learners.
  $S fig6 --runs 3 --steps 2000000 --initial-q 10 --alpha 0.6 $Q \
    --out "$OUT/fig6_best_rates" --grid beta=0.03,0.1 --axes beta
  $S fig2 --runs 5 --trials 1000 $Q --out "$OUT/fig2_readings" --grid max_time=10,20 \
    --grid max_speed=0.5,3 --axes max_time,max_speed
) &
wait
$S table2 --workers 2 $Q --out "$OUT/table2_alpha_beta" --grid alpha=log:0.01:0.8:8 \
  --grid beta=log:0.001:0.2:8

