/* The chunk driver of a compiled closed loop: many fixed steps in one C call.
 *
 * Shipped with contirobot_casadi and compiled into every closed-loop library.
 * The generator prepends the defines below (the library's symbol prefix and
 * the loop's sizes), then driver_prelude.c (the symbol macros, CR_DECLARE, CR_NY,
 * cr_max, cr_outputs); everything else is plain C99.  The step size, the number
 * of steps per log sample, of plant sub-steps per control tick and of log
 * samples are run-time arguments, so changing dt, log_dt, control_rate or the
 * chunk length needs no rebuild.
 *
 *   CR_PREFIX   symbol prefix, e.g. contirobot
 *   CR_NS       state size (s = [xi; xid; z], the regular coordinates)
 *   CR_NQ       configuration size (the plant state is the first 2 CR_NQ entries)
 *   CR_NZ       controller-state size
 *   CR_NX       task-space size
 *   CR_NT       tensions logged per sample (tendon actuation), 0 with torque actuation;
 *               then loop_outputs has two more outputs (f, tau_c) and the held input
 *               of loop_control / plant_step is f (CR_NT) instead of tau (CR_NQ)
 *   CR_SAMPLED  1: sampled-data control (loop_control + plant_step),
 *               0: continuous control (loop_step)
 *
 * Re-entrant: no global or static mutable state, no allocation; every call
 * works in the arrays its caller passes.
 */
#if CR_SAMPLED
CR_DECLARE(loop_control)
CR_DECLARE(plant_step)
#else
CR_DECLARE(loop_step)
#endif

/* the held input: the tensions f with tendon actuation, else tau */
#if CR_NT
#define CR_NU CR_NT
#else
#define CR_NU CR_NQ
#endif
/* Own doubles at the start of w: two copies of [t; s], then the held input and zdot. */
#define CR_OWN_W (2 * (1 + CR_NS) + CR_NU + CR_NZ)

int CR(loop_run_work)(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                      casadi_int* sz_w) {
  casadi_int sz[4] = {4, 4, 0, 0};
  cr_max(CR(loop_outputs_work), sz);
#if CR_SAMPLED
  cr_max(CR(loop_control_work), sz);
  cr_max(CR(plant_step_work), sz);
#else
  cr_max(CR(loop_step_work), sz);
#endif
  *sz_arg = sz[0];
  *sz_res = sz[1];
  *sz_iw = sz[2];
  *sz_w = sz[3] + CR_OWN_W;
  return 0;
}

/* Log sample: [t; s] = a into ts_row, the outputs at it into y_row (y_row NULL: states
   only, loop_outputs not called).  -1 if loop_outputs failed, 1 if the sample diverged
   (not finite, or |s_i| > state_bound), else 0. */
static int cr_log_sample(const casadi_real* a, const casadi_real* P, casadi_real state_bound,
                         casadi_real* ts_row, casadi_real* y_row, const casadi_real** arg,
                         casadi_real** res, casadi_int* iw, casadi_real* w) {
  casadi_int i;
  int bad = 0;
  for (i = 0; i < 1 + CR_NS; ++i) ts_row[i] = a[i];
  if (y_row) bad = cr_outputs(a, P, y_row, arg, res, iw, w);
  if (bad < 0) return -1;
  for (i = 0; i < 1 + CR_NS; ++i)
    if (!isfinite(a[i]) || (i > 0 && fabs(a[i]) > state_bound)) bad = 1;
  return bad;
}

/* The one step of a tick (the step function, or each plant sub-step in sampled mode):
   its inputs in arg, its outputs in res[0..1] (t_next, s_next), under the generated step's
   calling convention; ctx is the step's own state between calls (loop_reuse.c's Newton
   matrix; unused by the generated step).  Nonzero if it failed. */
typedef int (*cr_step)(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                       casadi_real* w, void* ctx);

#if CR_SAMPLED
#define CR_STEP plant_step
#else
#define CR_STEP loop_step
#endif

/* The generated step (loop_step, or plant_step) as a cr_step: loop_run's. */
static int cr_plain_step(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                         casadi_real* w, void* ctx) {
  (void)ctx;
  return CR(CR_STEP)(arg, res, iw, w, 0) != 0;
}

/* One tick from ts = [t; s] into nx (which must not alias ts), each step by step(ctx). */
static int cr_tick(const casadi_real* ts, casadi_real* nx, const casadi_real* P, casadi_real h,
                   casadi_int substeps, cr_step step, void* ctx, const casadi_real** arg,
                   casadi_real** res, casadi_int* iw, casadi_real* w, casadi_real* tau,
                   casadi_real* zdot) {
#if CR_SAMPLED
  /* The controller at the tick, its torque held over `substeps` plant steps,
     its own state advanced by forward Euler over the control period. */
  casadi_int k, i;
  casadi_real* cur = nx;
  const casadi_real* src = ts;
  casadi_real buf[1 + 2 * CR_NQ];
  casadi_real period = (casadi_real)substeps * h;
  arg[0] = ts; arg[1] = ts + 1; arg[2] = P;
  res[0] = tau; res[1] = zdot;
  if (CR(loop_control)(arg, res, iw, w, 0)) return 1;
  /* Alternate between nx and buf so that the last plant step lands in nx. */
  for (k = 0; k < substeps; ++k) {
    cur = ((substeps - k) % 2 == 1) ? nx : buf;
    arg[0] = src; arg[1] = src + 1; arg[2] = tau; arg[3] = P; arg[4] = &h;
    res[0] = cur; res[1] = cur + 1;
    if (step(arg, res, iw, w, ctx)) return 1;
    src = cur;
  }
  for (i = 0; i < CR_NZ; ++i) nx[1 + 2 * CR_NQ + i] = ts[1 + 2 * CR_NQ + i] + period * zdot[i];
  return 0;
#else
  (void)substeps; (void)tau; (void)zdot;
  arg[0] = ts; arg[1] = ts + 1; arg[2] = P; arg[3] = &h;
  res[0] = nx; res[1] = nx + 1;
  return step(arg, res, iw, w, ctx);
#endif
}

/* The fixed-step chunk of loop_run (and loop_run_reuse): from ts0, n_log samples of
   ticks_per_log ticks each, every step by step(ctx); the driver's own doubles at the
   start of w (CR_OWN_W), sub_w what the generated functions may use.  The return codes
   of loop_run. */
static int cr_run(const casadi_real* ts0, const casadi_real* P, casadi_real h,
                  casadi_int substeps, casadi_int ticks_per_log, casadi_int n_log,
                  casadi_real state_bound, casadi_real* ts_log, casadi_real* y_log,
                  cr_step step, void* ctx, const casadi_real** arg, casadi_real** res,
                  casadi_int* iw, casadi_real* w, casadi_real* sub_w) {
  casadi_real* a = w;
  casadi_real* b = w + (1 + CR_NS);
  casadi_real* tau = w + 2 * (1 + CR_NS);
  casadi_real* zdot = tau + CR_NU;
  casadi_int i, j, k;
  if (!(h > 0) || substeps < 1 || ticks_per_log < 1 || n_log < 0) return -2;
  for (i = 0; i < 1 + CR_NS; ++i) a[i] = ts0[i];
  for (k = 0; k < n_log; ++k) {
    int bad;
    for (j = 0; j < ticks_per_log; ++j) {
      casadi_real* t;
      if (cr_tick(a, b, P, h, substeps, step, ctx, arg, res, iw, sub_w, tau, zdot)) return -1;
      t = a; a = b; b = t;
    }
    bad = cr_log_sample(a, P, state_bound, ts_log + k * (1 + CR_NS),
                        y_log ? y_log + k * CR_NY : 0, arg, res, iw, sub_w);
    if (bad < 0) return -1;
    /* Stop at the first sample that diverged (it is returned, for the report). */
    if (bad) return (int)(k + 1);
  }
  return (int)n_log;
}

int CR(loop_run)(const casadi_real* ts0, const casadi_real* P, casadi_real h,
                 casadi_int substeps, casadi_int ticks_per_log, casadi_int n_log,
                 casadi_real state_bound, casadi_real* ts_log, casadi_real* y_log,
                 const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w) {
  return cr_run(ts0, P, h, substeps, ticks_per_log, n_log, state_bound, ts_log, y_log,
                cr_plain_step, 0, arg, res, iw, w, w + CR_OWN_W);
}
