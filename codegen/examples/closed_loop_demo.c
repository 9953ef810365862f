/* The closed loop in C: experiment B (0.5 N on a wall) for 20 s, no Python involved.
 *
 * Built against a library from `python build.py --out DIR` (the default closed
 * loop: explicit impedance force control on experiment B).  It takes the
 * loop's initial state and parameters from contirobot_loop_defaults, then calls
 * contirobot_loop_step once per step of h, with work arrays allocated once
 * before the loop, and prints the final state (17 significant digits, one
 * "name values..." line each) so that a test can compare it with Python.
 *
 *   make BUILD=<build dir> closed_loop_demo
 *   ./closed_loop_demo [duration_s [h_s [Kd_x_tip]]]     (default 20 s, 5e-4 s)
 *
 * A gain is a runtime entry of P: the third argument overrides Kd on the tip's
 * x (the header's CONTIROBOT_P_<NAME> macros give every entry's offset).
 */
#include <stdio.h>
#include <stdlib.h>

#include "contirobot.h"

#ifndef CONTIROBOT_P_KD
#error "closed_loop_demo needs a library built with an impedance or impedance_force loop"
#endif

typedef struct {
  const casadi_real** arg;
  casadi_real** res;
  casadi_int* iw;
  casadi_real* w;
} Work;

typedef int (*work_fn)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);

static Work alloc_work(work_fn work) {
  casadi_int n_arg, n_res, n_iw, n_w;
  Work ws;
  work(&n_arg, &n_res, &n_iw, &n_w);
  ws.arg = calloc((size_t)n_arg + 1, sizeof(*ws.arg));
  ws.res = calloc((size_t)n_res + 1, sizeof(*ws.res));
  ws.iw = calloc((size_t)n_iw + 1, sizeof(*ws.iw));
  ws.w = calloc((size_t)n_w + 1, sizeof(*ws.w));
  if (!ws.arg || !ws.res || !ws.iw || !ws.w) { fprintf(stderr, "out of memory\n"); exit(1); }
  return ws;
}

static void free_work(Work* ws) { free(ws->arg); free(ws->res); free(ws->iw); free(ws->w); }

static casadi_int numel(const casadi_int* sp) { return sp[0] * sp[1]; }

static void print_vec(const char* name, const casadi_real* v, casadi_int n) {
  printf("%s", name);
  for (casadi_int i = 0; i < n; ++i) printf(" %.17g", v[i]);
  printf("\n");
}

int main(int argc, char** argv) {
  const casadi_int ns = numel(contirobot_loop_step_sparsity_in(1));
  const casadi_int np = numel(contirobot_loop_step_sparsity_in(2));
  const casadi_int nx = numel(contirobot_loop_outputs_sparsity_out(0));
  const casadi_int nq = numel(contirobot_loop_outputs_sparsity_out(3));
  const double duration = argc > 1 ? atof(argv[1]) : 20.0;
  const double h = argc > 2 ? atof(argv[2]) : 5e-4;
  casadi_real *s = malloc(sizeof(casadi_real) * ns), *s1 = malloc(sizeof(casadi_real) * ns);
  casadi_real *P = malloc(sizeof(casadi_real) * np);
  casadi_real *x = malloc(sizeof(casadi_real) * nx), *f = malloc(sizeof(casadi_real) * nx);
  casadi_real *xd = malloc(sizeof(casadi_real) * nx), *tau = malloc(sizeof(casadi_real) * nq);
  casadi_real t = 0.0, t1;
  long k, n_steps;
  Work step = alloc_work(contirobot_loop_step_work);
  Work outw = alloc_work(contirobot_loop_outputs_work);
  Work defw = alloc_work(contirobot_loop_defaults_work);
  if (!(duration > 0) || !(h > 0)) {
    fprintf(stderr, "usage: %s [duration_s > 0 [h_s > 0 [Kd_x_tip]]]\n", argv[0]);
    return 2;
  }
  n_steps = (long)(duration / h + 0.5);

  /* The experiment's s0 and P, as generated. */
  defw.res[0] = s; defw.res[1] = P;
  if (contirobot_loop_defaults(defw.arg, defw.res, defw.iw, defw.w, 0)) return 1;
  if (argc > 3) P[CONTIROBOT_P_KD + nx - 3] = atof(argv[3]);  /* Kd on the tip's x */

  /* The real-time part: no allocation, one call per step. */
  for (k = 0; k < n_steps; ++k) {
    casadi_real* tmp;
    step.arg[0] = &t; step.arg[1] = s; step.arg[2] = P; step.arg[3] = &h;
    step.res[0] = &t1; step.res[1] = s1;
    if (contirobot_loop_step(step.arg, step.res, step.iw, step.w, 0)) {
      fprintf(stderr, "loop_step failed at step %ld\n", k);
      return 1;
    }
    t = t1; tmp = s; s = s1; s1 = tmp;
  }

  outw.arg[0] = &t; outw.arg[1] = s; outw.arg[2] = P;
  outw.res[0] = x; outw.res[1] = xd; outw.res[2] = f; outw.res[3] = tau;
  if (contirobot_loop_outputs(outw.arg, outw.res, outw.iw, outw.w, 0)) return 1;
  printf("steps %ld\n", n_steps);
  print_vec("t", &t, 1);
  print_vec("s", s, ns);  /* [xi; xid; z]: the regular coordinates (see the header) */
  print_vec("tip", x + nx - 3, 3);
  print_vec("f_ext", f, nx);
  printf("final_force_N %.17g\n", f[nx - 3]);
  free_work(&step); free_work(&outw); free_work(&defw);
  free(s); free(s1); free(P); free(x); free(f); free(xd); free(tau);
  return 0;
}
