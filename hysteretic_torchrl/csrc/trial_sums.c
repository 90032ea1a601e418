/* Fig. 2's trial sums, one pass over a block: hysteretic_torchrl.experiments.fig2 */
#include <stdint.h>
void trial_sums(const float* reward, const uint8_t* done, int64_t steps, int64_t n_envs,
                float* returns, int64_t trials, int64_t* played, double* carry) {
    for (int64_t e = 0; e < n_envs; ++e) {
        double total = 0.0, base = -carry[e];  /* the block's sum; its sum at the last end */
        int64_t p = played[e];
        for (int64_t t = 0; t < steps; ++t) {
            total += (double)reward[t * n_envs + e];
            if (done[t * n_envs + e]) {
                if (p < trials) returns[e * trials + p] = (float)(total - base);
                p += 1;
                base = total;
            }
        }
        carry[e] = total - base;
        played[e] = p;
    }
}
