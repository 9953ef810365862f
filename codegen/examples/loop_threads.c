/* The loop step from several threads at once: each thread its own work arrays.
 *
 * Every thread runs the closed loop from the library's s0 with its own force
 * set-point (0.3 N + 0.1 N per thread, so that a mixed-up result shows) for
 * n_steps steps of h.  The same runs are first done one after another in the
 * main thread; the program prints "mismatches N" (bitwise comparison of the
 * final states) and exits 1 if N > 0.
 *
 *   make BUILD=<build dir> loop_threads
 *   ./loop_threads [n_threads [n_steps [h_s]]]        (default 4, 2000, 5e-4)
 */
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "contirobot.h"

#ifndef CONTIROBOT_P_FORCE
#error "loop_threads needs a library built with a force-controlled loop (impedance_force, admittance)"
#endif

#define MAX_THREADS 64

typedef struct {
  long n_steps;
  double h;
  casadi_int ns;
  casadi_real* P;      /* own copy, force set-point changed */
  casadi_real* s_out;  /* final state */
  const casadi_real** arg;
  casadi_real** res;
  casadi_int* iw;
  casadi_real* w;
  casadi_real* buf;    /* two state buffers */
  int status;
} Job;

static casadi_int numel(const casadi_int* sp) { return sp[0] * sp[1]; }

static void* run(void* p) {
  Job* job = p;
  casadi_real t = 0.0, t1;
  casadi_real* s = job->buf;
  casadi_real* s1 = job->buf + job->ns;
  long k;
  memcpy(s, job->s_out, sizeof(casadi_real) * (size_t)job->ns);  /* s_out holds s0 */
  job->status = 0;
  for (k = 0; k < job->n_steps; ++k) {
    casadi_real* tmp;
    job->arg[0] = &t; job->arg[1] = s; job->arg[2] = job->P; job->arg[3] = &job->h;
    job->res[0] = &t1; job->res[1] = s1;
    if (contirobot_loop_step(job->arg, job->res, job->iw, job->w, 0)) { job->status = 1; break; }
    t = t1; tmp = s; s = s1; s1 = tmp;
  }
  memcpy(job->s_out, s, sizeof(casadi_real) * (size_t)job->ns);
  return NULL;
}

static Job make_job(casadi_int ns, casadi_int np, const casadi_real* s0, const casadi_real* P0,
                    int i, long n_steps, double h) {
  casadi_int n_arg, n_res, n_iw, n_w;
  Job job;
  contirobot_loop_step_work(&n_arg, &n_res, &n_iw, &n_w);
  job.n_steps = n_steps; job.h = h; job.ns = ns;
  job.P = malloc(sizeof(casadi_real) * (size_t)np);
  job.s_out = malloc(sizeof(casadi_real) * (size_t)ns);
  job.buf = malloc(sizeof(casadi_real) * 2 * (size_t)ns);
  job.arg = calloc((size_t)n_arg + 1, sizeof(*job.arg));
  job.res = calloc((size_t)n_res + 1, sizeof(*job.res));
  job.iw = calloc((size_t)n_iw + 1, sizeof(*job.iw));
  job.w = calloc((size_t)n_w + 1, sizeof(*job.w));
  memcpy(job.P, P0, sizeof(casadi_real) * (size_t)np);
  memcpy(job.s_out, s0, sizeof(casadi_real) * (size_t)ns);
  job.P[CONTIROBOT_P_FORCE] = 0.3 + 0.1 * i;  /* the force set-point [N] */
  return job;
}

static void free_job(Job* j) {
  free(j->P); free(j->s_out); free(j->buf); free(j->arg); free(j->res); free(j->iw); free(j->w);
}

int main(int argc, char** argv) {
  const int n_threads = argc > 1 ? atoi(argv[1]) : 4;
  const long n_steps = argc > 2 ? atol(argv[2]) : 2000;
  const double h = argc > 3 ? atof(argv[3]) : 5e-4;
  const casadi_int ns = numel(contirobot_loop_step_sparsity_in(1));
  const casadi_int np = numel(contirobot_loop_step_sparsity_in(2));
  casadi_real* s0 = malloc(sizeof(casadi_real) * (size_t)ns);
  casadi_real* P0 = malloc(sizeof(casadi_real) * (size_t)np);
  Job seq[MAX_THREADS], par[MAX_THREADS];
  pthread_t th[MAX_THREADS];
  const casadi_real* arg[2] = {0, 0};
  casadi_real* res[2];
  int i, mismatches = 0;
  if (n_threads < 1 || n_threads > MAX_THREADS || n_steps < 1 || !(h > 0)) {
    fprintf(stderr, "usage: %s [n_threads 1..%d [n_steps [h_s]]]\n", argv[0], MAX_THREADS);
    return 2;
  }
  res[0] = s0; res[1] = P0;
  if (contirobot_loop_defaults(arg, res, NULL, NULL, 0)) return 1;
  for (i = 0; i < n_threads; ++i) {
    seq[i] = make_job(ns, np, s0, P0, i, n_steps, h);
    par[i] = make_job(ns, np, s0, P0, i, n_steps, h);
    run(&seq[i]);
  }
  for (i = 0; i < n_threads; ++i)
    if (pthread_create(&th[i], NULL, run, &par[i])) { fprintf(stderr, "pthread_create\n"); return 1; }
  for (i = 0; i < n_threads; ++i) pthread_join(th[i], NULL);
  for (i = 0; i < n_threads; ++i) {
    if (seq[i].status || par[i].status) { fprintf(stderr, "loop_step failed\n"); return 1; }
    if (memcmp(seq[i].s_out, par[i].s_out, sizeof(casadi_real) * (size_t)ns)) ++mismatches;
    /* s = [xi; xid; z]: s[0] = theta_1 cos(phi_1), the first regular coordinate */
    printf("thread %d xi_1 %.17g\n", i, par[i].s_out[0]);
  }
  /* Different set-points must give different states (else the test is vacuous). */
  if (n_threads > 1 && !memcmp(par[0].s_out, par[1].s_out, sizeof(casadi_real) * (size_t)ns))
    printf("warning: threads 0 and 1 agree\n");
  printf("mismatches %d\n", mismatches);
  for (i = 0; i < n_threads; ++i) { free_job(&seq[i]); free_job(&par[i]); }
  free(s0); free(P0);
  return mismatches ? 1 : 0;
}
