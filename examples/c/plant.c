/* An outside plant in C: x_k = Φ x_{k−1} + Γ u over each period, from the run's generated
 * contract header (structs, wake helpers, the run's A, B, x0 and tick rules) and libobsloop_c
 * (c/: the transport). Build and run, once `obsloop run --external plant` is waiting:
 *
 *   obsloop schema --run-id ID --c > obsloop_contract.h
 *   cargo build --release -p obsloop-c
 *   cc -O2 -I. -Ic/include examples/c/plant.c target/release/libobsloop_c.a -lpthread -ldl -lm -o plant
 *   ./plant ID
 *
 * docs/outside-processes.md walks through every step. */
#define _GNU_SOURCE
#include <math.h>
#include <stdio.h>
#include <string.h>
#include <time.h>

#include "obsloop_contract.h"
#include "obsloop_port.h"

#ifndef OBSLOOP_HAVE_RUN
#error "generate obsloop_contract.h with --run-id once the run is waiting (it carries the run's A, B and x0)"
#endif

enum { N = OBSLOOP_RUN_N, P = OBSLOOP_RUN_P, NP = OBSLOOP_RUN_N + OBSLOOP_RUN_P };

static uint64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

static void sleep_until_ns(uint64_t t) {
    struct timespec ts = {(time_t)(t / 1000000000u), (long)(t % 1000000000u)};
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) != 0) {
    }
}

static void mul(double r[NP][NP], double x[NP][NP], double y[NP][NP]) {
    double t[NP][NP];
    for (int i = 0; i < NP; i++)
        for (int j = 0; j < NP; j++) {
            t[i][j] = 0.0;
            for (int k = 0; k < NP; k++) t[i][j] += x[i][k] * y[k][j];
        }
    memcpy(r, t, sizeof t);
}

/* Φ and Γ from exp([[A, B], [0, 0]]·T) = [[Φ, Γ], [0, I]]: a Taylor series after scaling by
 * 2^s, then s squarings (the matrices are small and T short). */
static void discretise(double period_s, double phi[N][N], double gamma[N][P]) {
    double m[NP][NP] = {{0}}, e[NP][NP] = {{0}}, term[NP][NP] = {{0}};
    for (int i = 0; i < N; i++) {
        for (int j = 0; j < N; j++) m[i][j] = obsloop_run_a[i][j] * period_s;
        for (int j = 0; j < P; j++) m[i][N + j] = obsloop_run_b[i][j] * period_s;
    }
    double norm = 0.0;
    for (int i = 0; i < NP; i++) {
        double row = 0.0;
        for (int j = 0; j < NP; j++) row += fabs(m[i][j]);
        norm = row > norm ? row : norm;
    }
    int s = 0;
    while (norm / ldexp(1.0, s) > 0.5) s++;
    for (int i = 0; i < NP; i++) {
        for (int j = 0; j < NP; j++) m[i][j] = ldexp(m[i][j], -s);
        e[i][i] = term[i][i] = 1.0;
    }
    for (int k = 1; k < 20; k++) {
        mul(term, term, m);
        for (int i = 0; i < NP; i++)
            for (int j = 0; j < NP; j++) e[i][j] += (term[i][j] /= k);
    }
    for (int i = 0; i < s; i++) mul(e, e, e);
    for (int i = 0; i < N; i++) {
        for (int j = 0; j < N; j++) phi[i][j] = e[i][j];
        for (int j = 0; j < P; j++) gamma[i][j] = e[i][N + j];
    }
}

/* rules.tick0: until every loop topic has its publishers and subscribers, or the launcher's own
 * connect timeout has passed (it has given up on this run by then). */
static int wait_for_the_chain(obsloop_stage *st) {
    uint64_t deadline = now_ns() + OBSLOOP_RUN_CONNECT_TIMEOUT_NS;
    for (;;) {
        int ready = 1;
        for (int t = 0; t < 4; t++) {
            size_t pubs, subs;
            if (obsloop_stage_ports(st, t, &pubs, &subs) < 0) return -1;
            ready &= pubs >= obsloop_run_wait_for[t][0] && subs >= obsloop_run_wait_for[t][1];
        }
        if (ready) return 0;
        if (now_ns() > deadline) {
            fprintf(stderr, "plant: the loop did not connect within %.0f s: is run %s still waiting?\n",
                    OBSLOOP_RUN_CONNECT_TIMEOUT_NS * 1e-9, OBSLOOP_RUN_ID);
            return -1;
        }
        sleep_until_ns(now_ns() + 1000000u);
    }
}

int main(int argc, char **argv) {
    if (argc != 2 || strcmp(argv[1], OBSLOOP_RUN_ID) != 0) {
        fprintf(stderr, "usage: plant %s (the run this header was generated for)\n", OBSLOOP_RUN_ID);
        return 2;
    }
    double phi[N][N], gamma[N][P];
    discretise((double)OBSLOOP_RUN_PERIOD_NS * 1e-9, phi, gamma);
    obsloop_stage *st = obsloop_stage_open(OBSLOOP_RUN_ID, "plant", OBSLOOP_TOPIC_CONTROL, OBSLOOP_TOPIC_STATE);
    if (!st) return 1;
    uint32_t *wake = NULL;
    if (OBSLOOP_RUN_WAIT_EVENT && !(wake = obsloop_wake_open(OBSLOOP_WAKE_FILE_STATE))) {
        perror(OBSLOOP_WAKE_FILE_STATE);
        return 1;
    }
    if (wait_for_the_chain(st) < 0) return 1;
    uint64_t g = OBSLOOP_RUN_PERIOD_NS, r = 1000000u;
    while (r) { uint64_t t = g % r; g = r; r = t; }
    uint64_t t0 = (now_ns() + 20000000u + 999999u) / 1000000u * 1000000u + g / 2;

    double x[N], u[P] = {0}, ua[P];
    memcpy(x, obsloop_run_x0, sizeof x);
    int64_t applied = -1;
    obsloop_ControlMsg c;
    for (uint64_t k = 0; k < OBSLOOP_RUN_TICKS; k++) {
        uint64_t tk = t0 + k * OBSLOOP_RUN_PERIOD_NS;
        sleep_until_ns(tk);
        int got;
        while ((got = obsloop_stage_receive(st, &c, sizeof c)) == 1)
            if (c.h.seq < k && (int64_t)c.h.seq > applied && c.u.len == P) {
                memcpy(u, c.u.v, sizeof u);
                applied = (int64_t)c.h.seq;
            }
        if (got < 0) return 1;
        int stale = applied < 0 || (int64_t)k - applied > (int64_t)OBSLOOP_RUN_STALE_AFTER;
        for (int j = 0; j < P; j++) ua[j] = stale ? 0.0 : u[j];
        if (k > 0) {
            double next[N];
            for (int i = 0; i < N; i++) {
                next[i] = 0.0;
                for (int j = 0; j < N; j++) next[i] += phi[i][j] * x[j];
                for (int j = 0; j < P; j++) next[i] += gamma[i][j] * ua[j];
            }
            memcpy(x, next, sizeof x);
        }
        obsloop_StateMsg m;
        memset(&m, 0, sizeof m);
        m.h.seq = k;
        m.h.t_tick_ns = tk;
        m.h.period_ns = OBSLOOP_RUN_PERIOD_NS;
        m.h.t_sample_ns = now_ns();
        m.h.flags = k == OBSLOOP_RUN_LAST_SEQ ? OBSLOOP_FLAG_LAST : 0;
        m.x.len = N;
        m.u_applied.len = P;
        memcpy(m.x.v, x, sizeof x);
        memcpy(m.u_applied.v, ua, sizeof ua);
        m.h.t_pub_ns = now_ns();
        if (obsloop_stage_send(st, &m, sizeof m) < 0) return 1;
        if (wake) obsloop_wake_bump(wake);
    }
    sleep_until_ns(now_ns() + 50000000u); /* rules.end: the last control may still come */
    obsloop_stage_close(st);
    return 0;
}
