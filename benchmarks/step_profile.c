/* Per-step cost of a compiled closed loop through its own driver, for callgrind.
 *
 *   step_profile LIBRARY PREFIX H STEPS [REPEATS [STEPS_PER_LOG [NEWTON_REUSE]]]
 *
 * LIBRARY is a closed-loop library built with loop_defaults (embedded.library_code).
 * Starts from PREFIX_loop_defaults() (the experiment's initial state and P) and calls
 * PREFIX_loop_run once for STEPS steps of H seconds (one log sample, with the
 * driver's outputs and divergence check, every STEPS_PER_LOG steps; default 1), REPEATS times
 * from the same initial state.  Prints the wall-clock median per step [ns] over the
 * repeats and the final state, so that instruction counts (callgrind, which reports
 * PREFIX_loop_step and its callees inclusively) and timings come from the same run.
 * NEWTON_REUSE given: PREFIX_loop_run_reuse instead (a library with the split step,
 * SimOptions.newton_reuse > 1), keeping the Newton matrix over that many steps.
 * Linked with -ldl only.
 */
#define _POSIX_C_SOURCE 199309L
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

typedef long long int casadi_int;
typedef int (*fn_t)(const double**, double**, casadi_int*, double*, int);
typedef int (*work_t)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);
typedef int (*run_t)(const double*, const double*, double, casadi_int, casadi_int, casadi_int,
                     double, double*, double*, const double**, double**, casadi_int*, double*);
typedef int (*run_reuse_t)(const double*, const double*, double, casadi_int, casadi_int,
                           casadi_int, double, casadi_int, double*, double*, const double**,
                           double**, casadi_int*, double*);
typedef const casadi_int* (*sp_t)(casadi_int);

static void* sym(void* lib, const char* prefix, const char* fn) {
  char name[512];
  snprintf(name, sizeof name, "%s_%s", prefix, fn);
  void* s = dlsym(lib, name);
  if (!s) { fprintf(stderr, "missing symbol %s\n", name); exit(2); }
  return s;
}

static int cmp(const void* a, const void* b) {
  double x = *(const double*)a, y = *(const double*)b;
  return (x > y) - (x < y);
}

int main(int argc, char** argv) {
  if (argc < 5) {
    fprintf(stderr, "usage: %s LIBRARY PREFIX H STEPS [REPEATS]\n", argv[0]);
    return 2;
  }
  void* lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
  if (!lib) { fprintf(stderr, "%s\n", dlerror()); return 2; }
  const char* prefix = argv[2];
  double h = atof(argv[3]);
  long steps = atol(argv[4]);
  int repeats = argc > 5 ? atoi(argv[5]) : 1;
  long per_log = argc > 6 ? atol(argv[6]) : 1;
  long reuse = argc > 7 ? atol(argv[7]) : 0;
  if (!(h > 0) || steps < 1 || repeats < 1 || repeats > 99 || per_log < 1 || steps % per_log
      || (argc > 7 && reuse < 1)) {
    fprintf(stderr, "bad arguments\n");
    return 2;
  }
  fn_t defaults = (fn_t)sym(lib, prefix, "loop_defaults");
  sp_t def_sp = (sp_t)sym(lib, prefix, "loop_defaults_sparsity_out");
  work_t run_work = (work_t)sym(lib, prefix, reuse ? "loop_run_reuse_work" : "loop_run_work");
  run_t run = reuse ? NULL : (run_t)sym(lib, prefix, "loop_run");
  run_reuse_t run_reuse = reuse ? (run_reuse_t)sym(lib, prefix, "loop_run_reuse") : NULL;
  casadi_int ns = def_sp(0)[0], np_ = def_sp(1)[0];
  double* ts0 = calloc((size_t)ns + 1, sizeof *ts0);
  double* P = calloc((size_t)np_, sizeof *P);
  { double* r[2] = {ts0 + 1, P}; casadi_int iw0[1]; double w0[1]; defaults(NULL, r, iw0, w0, 0); }
  casadi_int n_arg, n_res, n_iw, n_w;
  run_work(&n_arg, &n_res, &n_iw, &n_w);
  const double** arg = calloc((size_t)n_arg + 1, sizeof *arg);
  double** res = calloc((size_t)n_res + 1, sizeof *res);
  casadi_int* iw = calloc((size_t)n_iw + 1, sizeof *iw);
  double* w = calloc((size_t)n_w + 1, sizeof *w);
  double* ts_log = malloc((size_t)steps * (size_t)(ns + 1) * sizeof *ts_log);
  double* y_log = malloc((size_t)steps * 256 * sizeof *y_log);  /* ny <= 256 */
  double per[99];
  for (int r = 0; r < repeats; ++r) {
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    long n_log = steps / per_log;
    int n = reuse ? run_reuse(ts0, P, h, 1, per_log, n_log, 1e6, reuse, ts_log, y_log, arg,
                              res, iw, w)
                  : run(ts0, P, h, 1, per_log, n_log, 1e6, ts_log, y_log, arg, res, iw, w);
    clock_gettime(CLOCK_MONOTONIC, &t1);
    if (n != n_log) {
      fprintf(stderr, "loop_run returned %d of %ld samples\n", n, n_log);
      return 1;
    }
    per[r] = ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) / steps;
  }
  qsort(per, (size_t)repeats, sizeof *per, cmp);
  printf("ns_per_step %.1f\n", per[repeats / 2]);
  printf("final");
  for (casadi_int i = 0; i <= ns; ++i)
    printf(" %.17g", ts_log[(steps / per_log - 1) * (ns + 1) + i]);
  printf("\n");
  return 0;
}
