/* This CPU's peak f32 rate: 12 independent chains of 8-wide AVX2 fused multiply-adds per thread,
   so the FMA units never wait on a result; no memory traffic. No real workload runs faster, so it
   is the ceiling for the FLOP counts that benchmarks/throughput.py prints.

     gcc -O3 -funroll-loops -mavx2 -mfma -pthread benchmarks/fma_peak.c -o /tmp/fma_peak
     /tmp/fma_peak 1 && /tmp/fma_peak 2          # threads
*/
#include <immintrin.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#define CHAINS 12
#define ROUNDS 200000000L /* per chain and thread */

static double seconds(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + 1e-9 * t.tv_nsec;
}

static void *work(void *out) {
    __m256 acc[CHAINS];
    const __m256 mul = _mm256_set1_ps(0.999999f), add = _mm256_set1_ps(1e-7f);
    for (int i = 0; i < CHAINS; i++) acc[i] = _mm256_set1_ps((float)i);
    for (long n = 0; n < ROUNDS; n++)
        for (int i = 0; i < CHAINS; i++) acc[i] = _mm256_fmadd_ps(acc[i], mul, add);
    float sum = 0, lanes[8]; /* used, so the loop is not optimised away */
    for (int i = 0; i < CHAINS; i++) {
        _mm256_storeu_ps(lanes, acc[i]);
        sum += lanes[0];
    }
    *(float *)out = sum;
    return NULL;
}

int main(int argc, char **argv) {
    int threads = argc > 1 ? atoi(argv[1]) : 1;
    if (threads < 1 || threads > 64) {
        fprintf(stderr, "fma_peak: threads must be 1 to 64, got %s\n", argv[1]);
        return 2;
    }
    pthread_t ids[64];
    float sums[64];
    double t0 = seconds();
    for (int i = 0; i < threads; i++) pthread_create(&ids[i], NULL, work, &sums[i]);
    for (int i = 0; i < threads; i++) pthread_join(ids[i], NULL);
    double dt = seconds() - t0;
    double flop = 16.0 * CHAINS * ROUNDS * threads; /* 8 lanes × (multiply + add) per FMA */
    printf("%d thread(s): %.1f GFLOP/s f32 FMA peak (%.2f s, checksum %g)\n", threads, flop / dt / 1e9, dt, sums[0]);
    return 0;
}
