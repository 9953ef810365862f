/* A C client of the generated library: no Python involved.
 *
 * It asks the library for its default parameter vector, then evaluates the
 * forward kinematics, the mass matrix and the forward dynamics at one
 * configuration, and prints them: on stdout one "name values..." line each
 * (17 significant digits, easy to parse), on stderr what each line holds and
 * its unit.
 *
 *   make BUILD=<build dir>    # the folder `python build.py --out <dir>` wrote
 *   ./forward_dynamics_demo [theta_1 phi_1 ... theta_n phi_n]      (radians)
 *   ./forward_dynamics_demo --bench N      (time N forward-dynamics calls)
 *
 * Exit status 2 on a bad argument (not a number, or the wrong count).
 */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "contirobot.h"

/* Query the work sizes of a function, allocate them, call it once. */
typedef int (*casadi_fn)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
typedef int (*work_fn)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);

typedef struct {
  casadi_fn fn;
  const casadi_real** arg;
  casadi_real** res;
  casadi_int* iw;
  casadi_real* w;
} Workspace;

static Workspace workspace(casadi_fn fn, work_fn work) {
  casadi_int n_arg, n_res, n_iw, n_w;
  Workspace ws;
  work(&n_arg, &n_res, &n_iw, &n_w);
  ws.fn = fn;
  ws.arg = calloc((size_t)n_arg + 1, sizeof(*ws.arg));
  ws.res = calloc((size_t)n_res + 1, sizeof(*ws.res));
  ws.iw = calloc((size_t)n_iw + 1, sizeof(*ws.iw));
  ws.w = calloc((size_t)n_w + 1, sizeof(*ws.w));
  return ws;
}

static void release(Workspace* ws) {
  free(ws->arg); free(ws->res); free(ws->iw); free(ws->w);
}

static void print_vec(const char* name, const casadi_real* v, casadi_int n) {
  printf("%s", name);
  for (casadi_int i = 0; i < n; ++i) printf(" %.17g", v[i]);
  printf("\n");
}

/* Parse all of text as a finite number into *out: 0 on success, -1 otherwise. */
static int parse_number(const char* text, double* out) {
  char* end = NULL;
  errno = 0;
  *out = strtod(text, &end);
  return (end == text || *end != '\0' || errno == ERANGE || !isfinite(*out)) ? -1 : 0;
}

static int usage(const char* prog, casadi_int nq) {
  fprintf(stderr, "usage: %s [q_1 ... q_%lld] | --bench N\n"
          "  q: %lld finite numbers [rad], theta_1 phi_1 ... (default: a fixed pose)\n"
          "  N: a whole number of forward-dynamics calls to time\n",
          prog, (long long)nq, (long long)nq);
  return 2;
}

/* Number of rows x columns of input or output i, from the sparsity pattern. */
static casadi_int numel(const casadi_int* sp) { return sp[0] * sp[1]; }

int main(int argc, char** argv) {
  const casadi_int nq = numel(contirobot_fk_sparsity_in(0));
  const casadi_int nx = numel(contirobot_fk_sparsity_out(0));
  const casadi_int np = numel(contirobot_default_params_sparsity_out(0));
  long bench = 0;
  casadi_real* p = calloc((size_t)np, sizeof(casadi_real));
  casadi_real* q = calloc((size_t)nq, sizeof(casadi_real));
  casadi_real* qd = calloc((size_t)nq, sizeof(casadi_real));
  casadi_real* tau = calloc((size_t)nq, sizeof(casadi_real));
  casadi_real* f_ext = calloc((size_t)nx, sizeof(casadi_real));
  casadi_real* x = calloc((size_t)nx, sizeof(casadi_real));
  casadi_real* m = calloc((size_t)(nq * nq), sizeof(casadi_real));
  casadi_real* qdd = calloc((size_t)nq, sizeof(casadi_real));

  if (argc == 3 && strcmp(argv[1], "--bench") == 0) {
    char* end = NULL;
    errno = 0;
    bench = strtol(argv[2], &end, 10);
    if (end == argv[2] || *end != '\0' || errno == ERANGE || bench < 1) {
      fprintf(stderr, "%s: --bench '%s' is not a whole number >= 1\n", argv[0], argv[2]);
      return usage(argv[0], nq);
    }
  } else if (argc == 1 + nq) {
    for (casadi_int i = 0; i < nq; ++i) {
      if (parse_number(argv[1 + i], &q[i])) {
        fprintf(stderr, "%s: argument %lld ('%s', q_%lld) is not a finite number\n", argv[0],
                (long long)(i + 1), argv[1 + i], (long long)(i + 1));
        return usage(argv[0], nq);
      }
    }
  } else if (argc != 1) {
    fprintf(stderr, "%s: expected %lld joint values, got %d arguments\n", argv[0],
            (long long)nq, argc - 1);
    return usage(argv[0], nq);
  }
  if (argc == 1 || bench) {
    for (casadi_int i = 0; i < nq; ++i) q[i] = (i % 2 == 0) ? 0.3 + 0.1 * (double)i : 0.2;
  }
  for (casadi_int i = 0; i < nq; ++i) qd[i] = 0.1 * (double)(i + 1);

  /* The library knows its own default robot: p = contirobot_default_params(). */
  Workspace wp = workspace(contirobot_default_params, contirobot_default_params_work);
  wp.res[0] = p;
  if (wp.fn(wp.arg, wp.res, wp.iw, wp.w, 0)) return 1;

  /* Inputs in the order contirobot_<f>_name_in(i) reports: fk(q, p). */
  Workspace wk = workspace(contirobot_fk, contirobot_fk_work);
  wk.arg[0] = q; wk.arg[1] = p; wk.res[0] = x;
  if (wk.fn(wk.arg, wk.res, wk.iw, wk.w, 0)) return 1;

  Workspace wm = workspace(contirobot_mass_matrix, contirobot_mass_matrix_work);
  wm.arg[0] = q; wm.arg[1] = p; wm.res[0] = m;
  if (wm.fn(wm.arg, wm.res, wm.iw, wm.w, 0)) return 1;

  /* forward_dynamics(q, qd, tau, f_ext, p) -> qdd */
  Workspace wf = workspace(contirobot_forward_dynamics, contirobot_forward_dynamics_work);
  wf.arg[0] = q; wf.arg[1] = qd; wf.arg[2] = tau; wf.arg[3] = f_ext; wf.arg[4] = p;
  wf.res[0] = qdd;

  if (bench > 0) {
    struct timespec t0, t1;
    double acc = 0.0;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < bench; ++k) {
      q[0] = 0.3 + 1e-9 * (double)(k & 1023);  /* defeat any caching of inputs */
      wf.fn(wf.arg, wf.res, wf.iw, wf.w, 0);
      acc += qdd[0];
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    printf("forward_dynamics_ns %.3f\n",
           ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec))
               / (double)bench);
    printf("checksum %.6g\n", acc);
  } else {
    if (wf.fn(wf.arg, wf.res, wf.iw, wf.w, 0)) return 1;
    fprintf(stderr,
            "# %lld-section robot; one line per quantity on stdout: name, then its values\n"
            "#   inputs            names of forward_dynamics' inputs, in order\n"
            "#   p                 the %lld runtime parameters (SI), contirobot_default_params\n"
            "#   q [rad]           theta_1 phi_1 ... theta_%lld phi_%lld\n"
            "#   qd [rad/s]        their rates\n"
            "#   fk [m]            section end points x_1 y_1 z_1 ... x_%lld y_%lld z_%lld\n"
            "#   mass_matrix       M(q), %lldx%lld, column-major (SI units)\n"
            "#   forward_dynamics  qdd = M^-1 (tau - C qd - G - D qd) at tau = f_ext = 0 "
            "[rad/s^2]\n",
            (long long)(nq / 2), (long long)np, (long long)(nq / 2), (long long)(nq / 2),
            (long long)(nq / 2), (long long)(nq / 2), (long long)(nq / 2), (long long)nq,
            (long long)nq);
    printf("inputs");
    for (casadi_int i = 0; i < contirobot_forward_dynamics_n_in(); ++i)
      printf(" %s", contirobot_forward_dynamics_name_in(i));
    printf("\n");
    print_vec("p", p, np);
    print_vec("q", q, nq);
    print_vec("qd", qd, nq);
    print_vec("fk", x, nx);
    print_vec("mass_matrix", m, nq * nq);
    print_vec("forward_dynamics", qdd, nq);
  }
  release(&wp); release(&wk); release(&wm); release(&wf);
  free(p); free(q); free(qd); free(tau); free(f_ext); free(x); free(m); free(qdd);
  return 0;
}
