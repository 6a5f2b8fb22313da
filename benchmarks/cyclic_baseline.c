/* cyclic_baseline: the machine's own timer floor, measured like the Python loop measures itself.
 *
 * A cyclictest-like loop: clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) to absolute deadlines
 * (next += period), pinned to one CPU, SCHED_FIFO, mlockall; lateness = wake-up - deadline.
 * Overrun policy identical to rt/daemon/scheduler.py: a wake-up later than a whole period skips the
 * passed deadlines (counted), never catches up.
 *
 * usage: cyclic_baseline PERIOD_US SECONDS CPU PRIO [RAW_FILE [PHASE_US]]
 *        (CPU < 0: no pinning, PRIO <= 0: no FIFO; RAW_FILE: every cycle's lateness, int64 ns, in order;
 *        PHASE_US: the first deadline this much after one period from now, e.g. half a period to run beside
 *        another loop of the same period without colliding with it; t0_ns in the output is that deadline)
 * prints one JSON object: lateness p50/p99/p999/max in us, late_wakeups, missed, cycles, and what
 * the OS granted (fifo, pinned, mlockall).
 * build: cc -O2 -o cyclic_baseline cyclic_baseline.c   (benchmarks/bench_scheduler.py does this)
 */
#define _GNU_SOURCE
#include <errno.h>
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>
#include <unistd.h>

static int64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t)t.tv_sec * 1000000000LL + t.tv_nsec;
}

static int cmp64(const void *a, const void *b) {
    int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
    return (x > y) - (x < y);
}

static double pct(const int64_t *s, size_t n, double p) {
    if (n == 0) return 0.0;
    double r = p / 100.0 * (double)(n - 1);
    size_t i = (size_t)r;
    double f = r - (double)i;
    double v = (double)s[i];
    if (i + 1 < n) v += f * (double)(s[i + 1] - s[i]);
    return v / 1000.0;
}

int main(int argc, char **argv) {
    if (argc < 5 || argc > 7) {
        fprintf(stderr, "usage: %s PERIOD_US SECONDS CPU PRIO [RAW_FILE [PHASE_US]]\n", argv[0]);
        return 2;
    }
    long period_us = atol(argv[1]);
    double seconds = atof(argv[2]);
    int cpu = atoi(argv[3]), prio = atoi(argv[4]);
    if (period_us <= 0 || seconds <= 0) {
        fprintf(stderr, "period and seconds must be positive\n");
        return 2;
    }
    int pinned = 0, fifo = 0, locked = 0;
    if (cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(cpu, &set);
        pinned = sched_setaffinity(0, sizeof set, &set) == 0;
    }
    size_t n = (size_t)(seconds * 1e6 / (double)period_us) + 1;
    int64_t *lat = calloc(n, sizeof *lat);
    if (!lat) {
        fprintf(stderr, "out of memory\n");
        return 1;
    }
    memset(lat, 0, n * sizeof *lat); /* touch every page before locking */
    locked = mlockall(MCL_CURRENT | MCL_FUTURE) == 0;
    if (prio > 0) {
        struct sched_param sp = {.sched_priority = prio};
        fifo = sched_setscheduler(0, SCHED_FIFO, &sp) == 0;
    }
    const int64_t period = (int64_t)period_us * 1000;
    int64_t phase = argc == 7 ? (int64_t)atol(argv[6]) * 1000 : 0;
    int64_t next = now_ns() + period + phase;
    const int64_t t0 = next;
    long late_wakeups = 0, missed = 0;
    size_t i;
    for (i = 0; i < n; i++) {
        struct timespec ts = {.tv_sec = next / 1000000000LL, .tv_nsec = next % 1000000000LL};
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
        }
        int64_t t = now_ns();
        int64_t l = t - next;
        lat[i] = l;
        if (l >= period) {
            late_wakeups++;
            missed += l / period;
            next += (l / period) * period;
        }
        next += period;
    }
    /* the measurement is over: leave SCHED_FIFO and the measured CPU before writing and sorting. A 60-minute
     * soak's 3.6 M samples take ~0.3 s to sort: at the control loop's own FIFO priority on its CPU that stalled
     * the loop it runs beside by 361 ms; at SCHED_OTHER on that CPU, writing the 29 MB still delayed it 5 ms
     * (one long write() in the kernel) */
    if (fifo) {
        struct sched_param sp0 = {.sched_priority = 0};
        sched_setscheduler(0, SCHED_OTHER, &sp0);
    }
    if (pinned) {
        cpu_set_t rest;
        CPU_ZERO(&rest);
        long ncpu = sysconf(_SC_NPROCESSORS_ONLN);
        for (long c = 0; c < ncpu && c < CPU_SETSIZE; c++)
            if (c != cpu)
                CPU_SET(c, &rest);
        if (CPU_COUNT(&rest) > 0)
            sched_setaffinity(0, sizeof rest, &rest);
    }
    if (argc >= 6) {
        FILE *f = fopen(argv[5], "wb");
        if (!f || fwrite(lat, sizeof *lat, n, f) != n) {
            fprintf(stderr, "cannot write %s\n", argv[5]);
            return 1;
        }
        fclose(f);
    }
    qsort(lat, n, sizeof *lat, cmp64);
    printf("{\"tool\": \"cyclic_baseline\", \"cycles\": %zu, \"period_us\": %ld, "
           "\"lateness_us\": {\"p50\": %.3f, \"p99\": %.3f, \"p999\": %.3f, \"max\": %.3f}, "
           "\"late_wakeups\": %ld, \"missed_periods\": %ld, \"fifo\": %s, \"pinned\": %s, \"mlockall\": %s, "
           "\"t0_ns\": %lld}\n",
           n, period_us, pct(lat, n, 50), pct(lat, n, 99), pct(lat, n, 99.9), (double)lat[n - 1] / 1000.0,
           late_wakeups, missed, fifo ? "true" : "false", pinned ? "true" : "false", locked ? "true" : "false",
           (long long)t0);
    free(lat);
    return 0;
}
