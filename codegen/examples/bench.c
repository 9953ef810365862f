/* Time one generated function in a C loop: the machine's own limit for this code.
 *
 *   bench LIBRARY PREFIX FUNCTION [CALLS]
 *   e.g. bench build/contirobot/lib/libcontirobot.so contirobot forward_dynamics 200000
 *
 * Inputs: "p" gets PREFIX_default_params(); every other input gets fixed values in
 * [0.1, 0.9] (a bent configuration, nonzero rates).  Prints the median of 9 timed
 * batches in nanoseconds per call.  Linked with -ldl only: it takes any library
 * produced by build.py, whatever its functions.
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
typedef casadi_int (*count_t)(void);
typedef const char* (*name_t)(casadi_int);
typedef const casadi_int* (*sp_t)(casadi_int);

static void* sym(void* lib, const char* prefix, const char* fn, const char* suffix) {
  char name[512];
  snprintf(name, sizeof name, "%s_%s%s", prefix, fn, suffix);
  void* s = dlsym(lib, name);
  if (!s) { fprintf(stderr, "missing symbol %s\n", name); exit(2); }
  return s;
}

static int cmp(const void* a, const void* b) {
  double x = *(const double*)a, y = *(const double*)b;
  return (x > y) - (x < y);
}

int main(int argc, char** argv) {
  if (argc < 4) { fprintf(stderr, "usage: %s LIBRARY PREFIX FUNCTION [CALLS]\n", argv[0]); return 2; }
  void* lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
  if (!lib) { fprintf(stderr, "%s\n", dlerror()); return 2; }
  const char* prefix = argv[2];
  long calls = argc > 4 ? atol(argv[4]) : 100000;
  fn_t f = (fn_t)sym(lib, prefix, argv[3], "");
  work_t work = (work_t)sym(lib, prefix, argv[3], "_work");
  count_t n_in = (count_t)sym(lib, prefix, argv[3], "_n_in");
  count_t n_out = (count_t)sym(lib, prefix, argv[3], "_n_out");
  name_t name_in = (name_t)sym(lib, prefix, argv[3], "_name_in");
  sp_t sp_in = (sp_t)sym(lib, prefix, argv[3], "_sparsity_in");
  sp_t sp_out = (sp_t)sym(lib, prefix, argv[3], "_sparsity_out");
  fn_t fp = (fn_t)sym(lib, prefix, "default_params", "");
  sp_t fp_sp = (sp_t)sym(lib, prefix, "default_params", "_sparsity_out");

  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  const double** arg = calloc((size_t)sz_arg + 1, sizeof *arg);
  double** res = calloc((size_t)sz_res + 1, sizeof *res);
  casadi_int* iw = calloc((size_t)sz_iw + 1, sizeof *iw);
  double* w = calloc((size_t)sz_w + 1, sizeof *w);
  double* p = calloc((size_t)(fp_sp(0)[0] * fp_sp(0)[1]), sizeof *p);
  { double* r[1] = {p}; casadi_int iw0[1]; double w0[1]; fp(NULL, r, iw0, w0, 0); }
  for (casadi_int i = 0; i < n_in(); ++i) {
    casadi_int n = sp_in(i)[0] * sp_in(i)[1];
    if (strcmp(name_in(i), "p") == 0) { arg[i] = p; continue; }
    double* v = calloc((size_t)n + 1, sizeof *v);
    for (casadi_int k = 0; k < n; ++k) v[k] = 0.1 + 0.8 * (double)((k * 7 + i * 3) % 10) / 10.0;
    arg[i] = v;
  }
  for (casadi_int j = 0; j < n_out(); ++j)
    res[j] = calloc((size_t)(sp_out(j)[0] * sp_out(j)[1]) + 1, sizeof(double));

  enum { BATCHES = 9 };
  double ns[BATCHES], sink = 0.0;
  long per = calls / BATCHES > 0 ? calls / BATCHES : 1;
  for (long k = 0; k < per / 10 + 1; ++k) f(arg, res, iw, w, 0);  /* warm up */
  for (int b = 0; b < BATCHES; ++b) {
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < per; ++k) { f(arg, res, iw, w, 0); sink += res[0][0]; }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    ns[b] = ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) / (double)per;
  }
  qsort(ns, BATCHES, sizeof ns[0], cmp);
  printf("%s_%s %.1f ns/call (median of %d x %ld calls; checksum %.3g)\n", prefix, argv[3],
         ns[BATCHES / 2], BATCHES, per, sink);
  return 0;
}
