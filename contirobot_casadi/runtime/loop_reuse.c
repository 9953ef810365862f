/* The Newton matrix kept over several fixed steps (SimOptions.newton_reuse > 1).
 *
 * Appended to loop_run.c (same translation unit: its macros and helpers) in a library
 * generated with the split step: instead of one step function it has the step's Newton
 * matrix and its stages,
 *
 *   continuous: loop_newton(t, s, P, h) -> (w_inv, contact),
 *               loop_stages(t, s, P, h, w_inv) -> (t_next, s_next, contact)
 *   sampled:    plant_newton(t, s_plant, u, P, h) -> (w_inv, contact),
 *               plant_stages(t, s_plant, u, P, h, w_inv) -> (t_next, s_plant_next, contact)
 *
 * where contact is a number for the unilateral walls touched (embedded.contact_code) at
 * the step's start (newton) and end (stages).  This file adds
 *
 *   loop_step / plant_step   the one-step function loop_run calls (and a C caller may):
 *                            a fresh w_inv, then the stages;
 *   loop_run_reuse           loop_run with one more run-time argument, newton_reuse:
 *                            w_inv is evaluated on the first step (plant sub-step) of the
 *                            call, every newton_reuse steps after it and on the step after
 *                            one that changed the contact code from the matrix's (a contact
 *                            made or broken changes the loop's stiffness by the wall's), and
 *                            kept in the driver's own work in between (1: every step).
 *
 * The stages converge to the same solution with any matrix close enough to the current
 * one (simplified Newton); a stale one only converges more slowly, so with few Newton
 * iterations the step's error can grow with newton_reuse, and a step can even go
 * unstable (BENCHMARKS.md, third pass).
 *
 *   CR_NW   entries of w_inv (m x m, m = the Newton unknowns)
 *
 * Re-entrant like loop_run.c: the refresh count and contact code are locals of each call,
 * w_inv lives in the caller's w.
 */
#ifndef CR_NW
#error "loop_reuse.c needs CR_NW (the entries of the Newton matrix)"
#endif

#if CR_SAMPLED
CR_DECLARE(plant_newton)
CR_DECLARE(plant_stages)
#define CR_NEWTON plant_newton
#define CR_STAGES plant_stages
#define CR_STEP_NIN 5 /* t, s_plant, u, P, h: w_inv is input 5 of the stages */
#else
CR_DECLARE(loop_newton)
CR_DECLARE(loop_stages)
#define CR_NEWTON loop_newton
#define CR_STAGES loop_stages
#define CR_STEP_NIN 4 /* t, s, P, h: w_inv is input 4 of the stages */
#endif

int CR_CAT(CR(CR_STEP), work)(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                              casadi_int* sz_w) {
  casadi_int sz[4] = {CR_STEP_NIN + 1, 3, 0, 0};
  cr_max(CR_CAT(CR(CR_NEWTON), work), sz);
  cr_max(CR_CAT(CR(CR_STAGES), work), sz);
  *sz_arg = sz[0];
  *sz_res = sz[1];
  *sz_iw = sz[2];
  *sz_w = sz[3] + CR_NW;
  return 0;
}

/* w_inv and the contact code at the step's start; arg holds the step's inputs. */
static int cr_newton(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                     casadi_real* w, casadi_real* w_inv, casadi_real* contact) {
  casadi_real* r0 = res[0];
  casadi_real* r1 = res[1];
  int bad;
  res[0] = w_inv; res[1] = contact;
  bad = CR(CR_NEWTON)(arg, res, iw, w, 0) != 0;
  res[0] = r0; res[1] = r1;
  return bad;
}

/* The step's inputs in arg (the first CR_STEP_NIN), its outputs in res[0..1]: the stages,
   and the contact code at the step's end into contact. */
static int cr_stages(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                     casadi_real* w, const casadi_real* w_inv, casadi_real* contact) {
  casadi_real* r2 = res[2];
  int bad;
  arg[CR_STEP_NIN] = w_inv;
  res[2] = contact;
  bad = CR(CR_STAGES)(arg, res, iw, w, 0) != 0;
  res[2] = r2;
  return bad;
}

/* One step with a fresh matrix, under the generated step's name and calling convention
   (w: the work sizes of its _work function, the matrix in its first CR_NW doubles). */
int CR(CR_STEP)(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w,
                int mem) {
  casadi_real contact;
  (void)mem;
  if (cr_newton(arg, res, iw, w + CR_NW, w, &contact)) return 1;
  return cr_stages(arg, res, iw, w + CR_NW, w, &contact);
}

int CR(loop_run_reuse_work)(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                            casadi_int* sz_w) {
  CR(loop_run_work)(sz_arg, sz_res, sz_iw, sz_w);
  *sz_w += CR_NW;
  return 0;
}

/* What the split step keeps between steps: the matrix (in the driver's own work), the
   steps per matrix, the steps since it was evaluated (0: evaluate it now) and the contact
   code where it was. */
typedef struct {
  casadi_real* w_inv;
  casadi_int reuse;
  casadi_int age;
  casadi_real contact;
} cr_keep;

/* The split step from the step's inputs in arg, as a cr_step with ctx a cr_keep: the
   matrix refreshed when age is 0; age set to 0 after reuse steps, or after a step that
   ended in another contact state than the matrix's point. */
static int cr_split_step(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                         casadi_real* w, void* ctx) {
  cr_keep* keep = (cr_keep*)ctx;
  casadi_real contact;
  if (keep->age == 0 && cr_newton(arg, res, iw, w, keep->w_inv, &keep->contact)) return 1;
  if (cr_stages(arg, res, iw, w, keep->w_inv, &contact)) return 1;
  keep->age = (keep->age + 1) % keep->reuse;
  if (contact != keep->contact) keep->age = 0;
  return 0;
}

int CR(loop_run_reuse)(const casadi_real* ts0, const casadi_real* P, casadi_real h,
                       casadi_int substeps, casadi_int ticks_per_log, casadi_int n_log,
                       casadi_real state_bound, casadi_int newton_reuse, casadi_real* ts_log,
                       casadi_real* y_log, const casadi_real** arg, casadi_real** res,
                       casadi_int* iw, casadi_real* w) {
  /* the matrix right after the driver's own doubles, the generated functions' work after it */
  cr_keep keep;
  keep.w_inv = w + CR_OWN_W;
  keep.reuse = newton_reuse;
  keep.age = 0;
  keep.contact = 0.0;
  if (newton_reuse < 1) return -2;
  return cr_run(ts0, P, h, substeps, ticks_per_log, n_log, state_bound, ts_log, y_log,
                cr_split_step, &keep, arg, res, iw, w, keep.w_inv + CR_NW);
}
