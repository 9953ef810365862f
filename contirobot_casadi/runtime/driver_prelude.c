/* The common head of the chunk drivers (loop_run.c and esdirk_run.c).
 *
 * Shipped with contirobot_casadi; the generator puts it after its defines
 * (CR_PREFIX, CR_NS, CR_NQ, CR_NZ, CR_NX, CR_NT, CR_SAMPLED) and before the
 * driver: the symbol names, the declarations of the generated functions, the
 * size of one output row, the outputs at a logged sample, and loop_outputs_log,
 * the outputs of many logged samples after a run of states only.  Plain C99.
 */
#include <math.h>

#ifndef casadi_real
#define casadi_real double
#endif
#ifndef casadi_int
#define casadi_int long long int
#endif

#define CR_CAT2(a, b) a##_##b
#define CR_CAT(a, b) CR_CAT2(a, b)
#define CR(name) CR_CAT(CR_PREFIX, name)

typedef int (*cr_work)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);

/* The prototypes CasADi generates for a function f and its work sizes. */
#define CR_DECLARE(f) \
  int CR(f)(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, \
            int mem); \
  int CR_CAT(CR(f), work)(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, \
                          casadi_int* sz_w);

#ifndef CR_NT
#define CR_NT 0
#endif
#if CR_NT
/* y = [x; x_d; f_ext; tau; f; tau_c] with tendon actuation */
#define CR_NY (3 * CR_NX + 2 * CR_NQ + CR_NT)
#else
/* y = [x; x_d; f_ext; tau] */
#define CR_NY (3 * CR_NX + CR_NQ)
#endif

/* sz[0..3] = the larger of sz and the work sizes of one generated function. */
static void cr_max(cr_work work, casadi_int* sz) {
  casadi_int s[4];
  int i;
  work(&s[0], &s[1], &s[2], &s[3]);
  for (i = 0; i < 4; ++i) if (s[i] > sz[i]) sz[i] = s[i];
}

CR_DECLARE(loop_outputs)

/* The outputs y = loop_outputs(t, s, P) at ts = [t; s] into y_row (CR_NY doubles).  -1 if
   loop_outputs failed, 1 if an output is not finite, else 0. */
static int cr_outputs(const casadi_real* ts, const casadi_real* P, casadi_real* y_row,
                      const casadi_real** arg, casadi_real** res, casadi_int* iw,
                      casadi_real* w) {
  casadi_int i;
  arg[0] = ts; arg[1] = ts + 1; arg[2] = P;
  res[0] = y_row; res[1] = y_row + CR_NX; res[2] = y_row + 2 * CR_NX;
  res[3] = y_row + 3 * CR_NX;
#if CR_NT
  res[4] = y_row + 3 * CR_NX + CR_NQ; res[5] = y_row + 3 * CR_NX + CR_NQ + CR_NT;
#endif
  if (CR(loop_outputs)(arg, res, iw, w, 0)) return -1;
  for (i = 0; i < CR_NY; ++i)
    if (!isfinite(y_row[i])) return 1;
  return 0;
}

CR_DECLARE(loop_task_outputs)

/* One row of loop_task_outputs: [x; x_d; f_ext], the task-space outputs only. */
#define CR_NY_TASK (3 * CR_NX)

int CR(loop_outputs_log_work)(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                              casadi_int* sz_w) {
  casadi_int sz[4] = {3, 6, 0, 0};
  cr_max(CR(loop_outputs_work), sz);
  cr_max(CR(loop_task_outputs_work), sz);
  *sz_arg = sz[0];
  *sz_res = sz[1];
  *sz_iw = sz[2];
  *sz_w = sz[3];
  return 0;
}

/* The outputs at n logged samples ts_log (n rows [t; s] of 1 + CR_NS) into y_log (n rows):
   task 0, loop_outputs (CR_NY per row); task 1, loop_task_outputs (CR_NY_TASK per row:
   x, x_d, f_ext without the controller's torque, the one costly output).  For a run of
   states only (a driver's y_log NULL) whose outputs are wanted after all, or in part.
   0, -1 if a generated function failed, -2 on a bad argument.  Finiteness is the
   caller's to check. */
int CR(loop_outputs_log)(casadi_int n, const casadi_real* ts_log, const casadi_real* P,
                         casadi_int task, casadi_real* y_log, const casadi_real** arg,
                         casadi_real** res, casadi_int* iw, casadi_real* w) {
  casadi_int k, j;
  if (n < 0 || (task != 0 && task != 1)) return -2;
  for (k = 0; k < n; ++k) {
    const casadi_real* ts = ts_log + k * (1 + CR_NS);
    if (task) {
      casadi_real* y = y_log + k * CR_NY_TASK;
      arg[0] = ts; arg[1] = ts + 1; arg[2] = P;
      for (j = 0; j < 3; ++j) res[j] = y + j * CR_NX;
      if (CR(loop_task_outputs)(arg, res, iw, w, 0)) return -1;
    } else if (cr_outputs(ts, P, y_log + k * CR_NY, arg, res, iw, w) < 0) {
      return -1;
    }
  }
  return 0;
}
