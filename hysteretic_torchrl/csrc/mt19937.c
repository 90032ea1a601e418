/* torch's CPU uniform_ for float32, from a generator's get_state bytes: hysteretic_torchrl.mt19937 */
#include <string.h>
#define N 624
#define M 397
static inline uint32_t twist(uint32_t u, uint32_t v) {
    return (((u & 0x80000000u) | (v & 0x7fffffffu)) >> 1) ^ ((v & 1u) ? 0x9908b0dfu : 0u);
}
/* at::mt19937's next_state */
CLIB_CLONES static void next_state(uint32_t* s) {
    int k = 0;
    for (; k < N - M; ++k) s[k] = s[k + M] ^ twist(s[k], s[k + 1]);
    for (; k < N - 1; ++k) s[k] = s[k + M - N] ^ twist(s[k], s[k + 1]);
    s[N - 1] = s[M - 1] ^ twist(s[N - 1], s[0]);
}
/* n uniforms in [0, 1) as torch's CPU uniform_ makes them for float32, from the generator
   state bytes of get_state (updated in place: left, next and the engine's words). */
CLIB_CLONES void uniforms(unsigned char* bytes, float* out, int64_t n) {
    int32_t left;
    uint64_t next64, words[N];
    uint32_t s[N];
    memcpy(&left, bytes + 8, 4);
    memcpy(&next64, bytes + 16, 8);
    memcpy(words, bytes + 24, sizeof(words));
    for (int k = 0; k < N; ++k) s[k] = (uint32_t)words[k];
    uint32_t next = (uint32_t)next64;
    int64_t i = 0;
    while (i < n) {
        /* torch decrements left before each number and refills the state when it hits 0 */
        if (left == 1) { next_state(s); left = N + 1; next = 0; }
        int64_t k = left - 1;
        if (k > n - i) k = n - i;
        for (int64_t j = 0; j < k; ++j) {
            uint32_t y = s[next + j];
            y ^= (y >> 11);
            y ^= (y << 7) & 0x9d2c5680u;
            y ^= (y << 15) & 0xefc60000u;
            y ^= (y >> 18);
            out[i + j] = (float)(y & 0xffffffu) * (1.0f / 16777216.0f);
        }
        i += k; next += (uint32_t)k; left -= (int32_t)k;
    }
    for (int k = 0; k < N; ++k) words[k] = s[k];
    next64 = next;
    memcpy(bytes + 8, &left, 4);
    memcpy(bytes + 16, &next64, 8);
    memcpy(bytes + 24, words, sizeof(words));
}
