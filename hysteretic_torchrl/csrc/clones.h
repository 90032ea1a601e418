/* A source's preamble for its hot functions, marked CLIB_CLONES: GCC 6+ and Clang 14+ on
   x86-64 glibc build each twice, for AVX2 and for the baseline, and the loader picks the one the
   CPU runs (an ifunc), so one library serves every machine that shares the cache folder;
   elsewhere the baseline alone. The clones run the same operations in the same order (no FMA:
   AVX2 alone does not contract), so the numbers are the same. */
#include <stdint.h>
#if defined(__x86_64__) && defined(__GLIBC__) && \
    (defined(__clang__) ? __clang_major__ >= 14 : __GNUC__ >= 6)
#define CLIB_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define CLIB_CLONES
#endif
