/* The math functions the plant calls (sin, cos, atan2), on N pseudo-random arguments of the
 * ranges the drive sees (crank angles within +-4 rad), printed as C99 hex floats: each
 * platform's C library against the host's (tests/test_fmu_platforms.py). */
#if defined(_WIN32)
#define __USE_MINGW_ANSI_STDIO 1 /* C99 printf: %a */
#endif
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

static uint64_t state = 88172645463325252ULL;

static double uniform(void) { /* xorshift64, [0, 1) */
    state ^= state << 13;
    state ^= state >> 7;
    state ^= state << 17;
    return (double)(state >> 11) / 9007199254740992.0;
}

int main(int argc, char **argv) {
    long n = argc > 1 ? atol(argv[1]) : 100000;
    for (long i = 0; i < n; i++) {
        volatile double a = (2.0 * uniform() - 1.0) * 4.0, b = 3.0 * uniform() + 0.5;
        printf("%a %a %a\n", sin(a), cos(a), atan2(sin(a), b));
    }
    return 0;
}
