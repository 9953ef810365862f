/* FMI 2.0 co-simulation wrapper around a generated fixed-step closed loop.
 *
 * Part of contirobot_casadi (contirobot_casadi/fmu.py writes the configuration
 * header fmu_config.h and the generated step this file calls).  fmi2DoStep
 * advances the communication step H with the loop's own integrator, in
 * n = ceil(H / step_size) equal sub-steps, the disturbance inputs held over H;
 * the host needs no solver of its own.
 *
 * Re-entrant: every instance keeps its state and its work arrays in memory
 * allocated by fmi2Instantiate through the host's callbacks; fmi2DoStep,
 * fmi2GetReal and fmi2SetReal allocate nothing.  There is no global mutable
 * state, so several instances may run at once (from different threads too,
 * one thread per instance at a time, as FMI 2.0 requires).
 *
 * The loop's state is s = [xi; xid; z], in the regular coordinates xi of the
 * robot; the host sees the paper's (theta, phi): the q0 parameters are
 * converted by XI0 at initialisation and OUTPUTS gives q and tau in them.
 *
 * fmu_config.h defines:
 *   FMU_STEP, FMU_OUTPUTS, FMU_XI0   the generated functions (CasADi's convention):
 *       STEP(t, s, f_dist, P, h) -> s_next;
 *       OUTPUTS(t, s, P) -> x, x_d, f_ext, tau (of q), q;  XI0(q0, P) -> xi0
 *   FMU_GUID, FMU_NS, FMU_NP, FMU_NQ, FMU_NX, FMU_NU (= 3), FMU_NVR
 *   fmu_P0[FMU_NP], fmu_q0[FMU_NQ], fmu_s0[FMU_NS], fmu_h0   the values at export
 *   fmu_z0_src[FMU_NS - 2 FMU_NQ]   per controller state: index into P it
 *       starts from, or -1 (then fmu_s0's entry)
 *   fmu_vr_target[FMU_NVR], fmu_vr_index[FMU_NVR]: where each value reference
 *       lives (FMU_T_* below) and its index there
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"
#include "fmu_config.h"

#define FMU_NY (3 * FMU_NX + 2 * FMU_NQ)
#define FMU_NZ (FMU_NS - 2 * FMU_NQ)

/* Where a value reference lives. */
enum {
  FMU_T_P = 0,      /* a tunable parameter: an entry of P */
  FMU_T_PFIXED = 1, /* a fixed parameter in P (robot): settable before initialisation */
  FMU_T_U = 2,      /* an input: f_dist */
  FMU_T_Y = 3,      /* an output from OUTPUTS: [x; x_d; f_ext; tau; q] */
  FMU_T_S = 4,      /* an output read from the state s = [xi; xid; z] */
  FMU_T_Q0 = 5,     /* a fixed parameter: the initial configuration (theta, phi) */
  FMU_T_H = 6       /* a fixed parameter: the integrator's step size */
};

typedef enum { ST_INSTANTIATED, ST_INIT, ST_STEP, ST_TERMINATED, ST_ERROR } Phase;

typedef struct {
  double t;
  double h;
  double P[FMU_NP];
  double u[FMU_NU];
  double q0[FMU_NQ];
  double s[FMU_NS];
  int phase;
} Snapshot;

typedef struct {
  fmi2CallbackFunctions cb;
  char name[128];
  int logging;
  Phase phase;
  Snapshot v;            /* everything a host can save and restore */
  double s_next[FMU_NS];
  double y[FMU_NY];
  int y_valid;           /* y is up to date with v */
  /* CasADi work arrays, sized by the larger of the two functions */
  const casadi_real** arg;
  casadi_real** res;
  casadi_int* iw;
  casadi_real* w;
} Instance;

#define FMU_MAGIC 0x43524655u /* "CRFU": tags a serialized state */

static void logmsg(Instance* c, fmi2Status st, const char* cat, const char* fmt, ...) {
  char buf[512];
  va_list ap;
  if (c == NULL || c->cb.logger == NULL) return;
  if (!c->logging && st == fmi2OK) return;
  va_start(ap, fmt);
  vsnprintf(buf, sizeof buf, fmt, ap);
  va_end(ap);
  c->cb.logger(c->cb.componentEnvironment, c->name, st, cat, "%s", buf);
}

static fmi2Status fail(Instance* c, const char* fmt, const char* what) {
  logmsg(c, fmi2Error, "logStatusError", fmt, what);
  return fmi2Error;
}

static void set_defaults(Instance* c) {
  int i;
  c->v.t = 0.0;
  c->v.h = fmu_h0;
  memcpy(c->v.P, fmu_P0, sizeof c->v.P);
  for (i = 0; i < FMU_NU; ++i) c->v.u[i] = 0.0;
  for (i = 0; i < FMU_NQ; ++i) c->v.q0[i] = fmu_q0[i];
  memcpy(c->v.s, fmu_s0, sizeof c->v.s);
  c->y_valid = 0;
}

/* s = [xi(q0); 0; z0(P)]: the controller's state starts from its parameters where
 * it depends on them (admittance's filter starts at the force set-point).
 * Returns nonzero if the conversion of q0 failed. */
static int initial_state(Instance* c) {
  int i;
  c->arg[0] = c->v.q0;
  c->arg[1] = c->v.P;
  c->res[0] = c->v.s;
  if (FMU_XI0(c->arg, c->res, c->iw, c->w, 0)) return 1;
  for (i = 0; i < FMU_NQ; ++i) c->v.s[FMU_NQ + i] = fmu_s0[FMU_NQ + i];
  for (i = 0; i < FMU_NZ; ++i) {
    int src = fmu_z0_src[i];
    c->v.s[2 * FMU_NQ + i] = src >= 0 ? c->v.P[src] : fmu_s0[2 * FMU_NQ + i];
  }
  c->y_valid = 0;
  return 0;
}

static int outputs(Instance* c) {
  if (c->y_valid) return 0;
  if ((c->phase == ST_INSTANTIATED || c->phase == ST_INIT) && initial_state(c)) return 1;
  c->arg[0] = &c->v.t;
  c->arg[1] = c->v.s;
  c->arg[2] = c->v.P;
  c->res[0] = c->y;
  c->res[1] = c->y + FMU_NX;
  c->res[2] = c->y + 2 * FMU_NX;
  c->res[3] = c->y + 3 * FMU_NX;
  c->res[4] = c->y + 3 * FMU_NX + FMU_NQ;
  if (FMU_OUTPUTS(c->arg, c->res, c->iw, c->w, 0)) return 1;
  c->y_valid = 1;
  return 0;
}

/* --------------------------------------------------------------- inquiry */
const char* fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char* fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean on, size_t n,
                               const fmi2String cats[]) {
  Instance* c = (Instance*)comp;
  (void)n;
  (void)cats;
  if (c == NULL) return fmi2Error;
  c->logging = on ? 1 : 0;
  return fmi2OK;
}

/* --------------------------------------------------------------- life cycle */
fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid,
                              fmi2String resources, const fmi2CallbackFunctions* cb,
                              fmi2Boolean visible, fmi2Boolean logging) {
  Instance* c;
  casadi_int sz[4], sz2[4];
  int k;
  (void)resources;
  (void)visible;
  if (cb == NULL || cb->allocateMemory == NULL || cb->freeMemory == NULL) return NULL;
  if (type != fmi2CoSimulation) {
    if (cb->logger)
      cb->logger(cb->componentEnvironment, name, fmi2Error, "logStatusError",
                 "this FMU supports co-simulation only (fmi2CoSimulation)");
    return NULL;
  }
  if (guid == NULL || strcmp(guid, FMU_GUID) != 0) {
    if (cb->logger)
      cb->logger(cb->componentEnvironment, name, fmi2Error, "logStatusError",
                 "GUID mismatch: the binary is %s, modelDescription.xml says %s", FMU_GUID,
                 guid ? guid : "(null)");
    return NULL;
  }
  c = (Instance*)cb->allocateMemory(1, sizeof(Instance));
  if (c == NULL) return NULL;
  c->cb = *cb;
  snprintf(c->name, sizeof c->name, "%s", name ? name : "contirobot");
  c->logging = logging ? 1 : 0;
  FMU_STEP_WORK(&sz[0], &sz[1], &sz[2], &sz[3]);
  FMU_OUTPUTS_WORK(&sz2[0], &sz2[1], &sz2[2], &sz2[3]);
  for (k = 0; k < 4; ++k)
    if (sz2[k] > sz[k]) sz[k] = sz2[k];
  FMU_XI0_WORK(&sz2[0], &sz2[1], &sz2[2], &sz2[3]);
  for (k = 0; k < 4; ++k) {
    if (sz2[k] > sz[k]) sz[k] = sz2[k];
    if (sz[k] < 1) sz[k] = 1;
  }
  c->arg = (const casadi_real**)cb->allocateMemory((size_t)sz[0], sizeof(casadi_real*));
  c->res = (casadi_real**)cb->allocateMemory((size_t)sz[1], sizeof(casadi_real*));
  c->iw = (casadi_int*)cb->allocateMemory((size_t)sz[2], sizeof(casadi_int));
  c->w = (casadi_real*)cb->allocateMemory((size_t)sz[3], sizeof(casadi_real));
  if (!c->arg || !c->res || !c->iw || !c->w) {
    if (c->arg) cb->freeMemory((void*)c->arg);
    if (c->res) cb->freeMemory(c->res);
    if (c->iw) cb->freeMemory(c->iw);
    if (c->w) cb->freeMemory(c->w);
    cb->freeMemory(c);
    return NULL;
  }
  set_defaults(c);
  c->phase = ST_INSTANTIATED;
  return c;
}

void fmi2FreeInstance(fmi2Component comp) {
  Instance* c = (Instance*)comp;
  fmi2CallbackFreeMemory release;
  if (c == NULL) return;
  release = c->cb.freeMemory;
  release((void*)c->arg);
  release(c->res);
  release(c->iw);
  release(c->w);
  release(c);
}

fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean tol_defined, fmi2Real tol,
                               fmi2Real start, fmi2Boolean stop_defined, fmi2Real stop) {
  Instance* c = (Instance*)comp;
  (void)tol_defined;
  (void)tol;
  (void)stop_defined;
  (void)stop;
  if (c == NULL) return fmi2Error;
  if (c->phase != ST_INSTANTIATED) return fail(c, "%s", "fmi2SetupExperiment after initialisation");
  if (!isfinite(start)) return fail(c, "%s", "the start time must be finite");
  c->v.t = start;
  c->y_valid = 0;
  return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component comp) {
  Instance* c = (Instance*)comp;
  if (c == NULL) return fmi2Error;
  if (c->phase != ST_INSTANTIATED) return fail(c, "%s", "fmi2EnterInitializationMode twice");
  c->phase = ST_INIT;
  c->y_valid = 0;
  return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component comp) {
  Instance* c = (Instance*)comp;
  if (c == NULL) return fmi2Error;
  if (c->phase != ST_INIT) return fail(c, "%s", "fmi2ExitInitializationMode outside initialisation");
  if (initial_state(c))
    return fail(c, "%s", "converting the initial configuration q0 failed");
  c->phase = ST_STEP;
  return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component comp) {
  Instance* c = (Instance*)comp;
  if (c == NULL) return fmi2Error;
  c->phase = ST_TERMINATED;
  return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component comp) {
  Instance* c = (Instance*)comp;
  if (c == NULL) return fmi2Error;
  set_defaults(c);
  c->phase = ST_INSTANTIATED;
  return fmi2OK;
}

/* --------------------------------------------------------------- values */
fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t n,
                       fmi2Real value[]) {
  Instance* c = (Instance*)comp;
  size_t i;
  if (c == NULL) return fmi2Error;
  if (n > 0 && (vr == NULL || value == NULL)) return fail(c, "%s", "fmi2GetReal: NULL array");
  for (i = 0; i < n; ++i) {
    fmi2ValueReference r = vr[i];
    int k;
    if (r >= FMU_NVR) return fail(c, "fmi2GetReal: %s", "unknown value reference");
    k = fmu_vr_index[r];
    switch (fmu_vr_target[r]) {
      case FMU_T_P:
      case FMU_T_PFIXED: value[i] = c->v.P[k]; break;
      case FMU_T_U: value[i] = c->v.u[k]; break;
      case FMU_T_Q0: value[i] = c->v.q0[k]; break;
      case FMU_T_H: value[i] = c->v.h; break;
      case FMU_T_S:
        if ((c->phase == ST_INSTANTIATED || c->phase == ST_INIT) && initial_state(c))
          return fail(c, "%s", "converting the initial configuration q0 failed");
        value[i] = c->v.s[k];
        break;
      case FMU_T_Y:
        if (outputs(c)) return fail(c, "%s", "evaluating the outputs failed");
        value[i] = c->y[k];
        break;
      default: return fail(c, "%s", "corrupt value reference table");
    }
  }
  return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t n,
                       const fmi2Real value[]) {
  Instance* c = (Instance*)comp;
  size_t i;
  int before_run;
  if (c == NULL) return fmi2Error;
  if (n > 0 && (vr == NULL || value == NULL)) return fail(c, "%s", "fmi2SetReal: NULL array");
  if (c->phase == ST_TERMINATED || c->phase == ST_ERROR)
    return fail(c, "%s", "fmi2SetReal after termination or an error");
  before_run = c->phase == ST_INSTANTIATED || c->phase == ST_INIT;
  for (i = 0; i < n; ++i) {
    fmi2ValueReference r = vr[i];
    int k;
    if (r >= FMU_NVR) return fail(c, "fmi2SetReal: %s", "unknown value reference");
    if (!isfinite(value[i])) return fail(c, "fmi2SetReal: %s", "a value is not finite");
    k = fmu_vr_index[r];
    switch (fmu_vr_target[r]) {
      case FMU_T_P: c->v.P[k] = value[i]; break;
      case FMU_T_U: c->v.u[k] = value[i]; break;
      case FMU_T_PFIXED:
      case FMU_T_Q0:
      case FMU_T_H:
        if (!before_run)
          return fail(c, "fmi2SetReal: %s", "a fixed parameter set after initialisation");
        if (fmu_vr_target[r] == FMU_T_PFIXED) c->v.P[k] = value[i];
        else if (fmu_vr_target[r] == FMU_T_Q0) c->v.q0[k] = value[i];
        else if (value[i] > 0) c->v.h = value[i];
        else return fail(c, "fmi2SetReal: %s", "step_size must be > 0");
        break;
      default: return fail(c, "fmi2SetReal: %s", "outputs cannot be set");
    }
  }
  c->y_valid = 0;
  return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          fmi2Integer v[]) {
  (void)vr; (void)v;
  return n == 0 ? fmi2OK : fail((Instance*)c, "%s", "this FMU has no Integer variables");
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          const fmi2Integer v[]) {
  (void)vr; (void)v;
  return n == 0 ? fmi2OK : fail((Instance*)c, "%s", "this FMU has no Integer variables");
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          fmi2Boolean v[]) {
  (void)vr; (void)v;
  return n == 0 ? fmi2OK : fail((Instance*)c, "%s", "this FMU has no Boolean variables");
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          const fmi2Boolean v[]) {
  (void)vr; (void)v;
  return n == 0 ? fmi2OK : fail((Instance*)c, "%s", "this FMU has no Boolean variables");
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                         fmi2String v[]) {
  (void)vr; (void)v;
  return n == 0 ? fmi2OK : fail((Instance*)c, "%s", "this FMU has no String variables");
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                         const fmi2String v[]) {
  (void)vr; (void)v;
  return n == 0 ? fmi2OK : fail((Instance*)c, "%s", "this FMU has no String variables");
}

/* --------------------------------------------------------------- FMU state */
fmi2Status fmi2GetFMUstate(fmi2Component comp, fmi2FMUstate* state) {
  Instance* c = (Instance*)comp;
  Snapshot* snap;
  if (c == NULL || state == NULL) return fmi2Error;
  snap = (Snapshot*)*state;
  if (snap == NULL) {
    snap = (Snapshot*)c->cb.allocateMemory(1, sizeof(Snapshot));
    if (snap == NULL) return fail(c, "%s", "out of memory saving the FMU state");
  }
  *snap = c->v;
  snap->phase = (int)c->phase;
  *state = snap;
  return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component comp, fmi2FMUstate state) {
  Instance* c = (Instance*)comp;
  if (c == NULL || state == NULL) return fmi2Error;
  c->v = *(const Snapshot*)state;
  c->phase = (Phase)c->v.phase;
  c->y_valid = 0;
  return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component comp, fmi2FMUstate* state) {
  Instance* c = (Instance*)comp;
  if (c == NULL || state == NULL) return fmi2Error;
  if (*state) c->cb.freeMemory(*state);
  *state = NULL;
  return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component comp, fmi2FMUstate state, size_t* size) {
  (void)state;
  if (comp == NULL || size == NULL) return fmi2Error;
  *size = sizeof(unsigned) + sizeof(Snapshot);
  return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component comp, fmi2FMUstate state, fmi2Byte bytes[],
                                 size_t size) {
  unsigned magic = FMU_MAGIC;
  if (comp == NULL || state == NULL || bytes == NULL) return fmi2Error;
  if (size < sizeof magic + sizeof(Snapshot))
    return fail((Instance*)comp, "%s", "fmi2SerializeFMUstate: buffer too small");
  memcpy(bytes, &magic, sizeof magic);
  memcpy(bytes + sizeof magic, state, sizeof(Snapshot));
  return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component comp, const fmi2Byte bytes[], size_t size,
                                   fmi2FMUstate* state) {
  Instance* c = (Instance*)comp;
  unsigned magic;
  if (c == NULL || bytes == NULL || state == NULL) return fmi2Error;
  if (size != sizeof magic + sizeof(Snapshot)) return fail(c, "%s", "serialized state: wrong size");
  memcpy(&magic, bytes, sizeof magic);
  if (magic != FMU_MAGIC) return fail(c, "%s", "serialized state: not from this FMU");
  if (*state == NULL) {
    *state = c->cb.allocateMemory(1, sizeof(Snapshot));
    if (*state == NULL) return fail(c, "%s", "out of memory restoring the FMU state");
  }
  memcpy(*state, bytes + sizeof magic, sizeof(Snapshot));
  return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference z[], size_t nz,
                                        const fmi2Real du[], fmi2Real dz[]) {
  (void)u; (void)nu; (void)z; (void)nz; (void)du; (void)dz;
  return fail((Instance*)c, "%s", "directional derivatives are not provided");
}

/* --------------------------------------------------------------- co-simulation */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                       const fmi2Integer order[], const fmi2Real value[]) {
  (void)vr; (void)order; (void)value;
  return n == 0 ? fmi2OK : fail((Instance*)c, "%s", "inputs are held constant over a step "
                                "(canInterpolateInputs = false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                        const fmi2Integer order[], fmi2Real value[]) {
  (void)vr; (void)order; (void)value;
  return n == 0 ? fmi2OK : fail((Instance*)c, "%s", "output derivatives are not provided");
}

fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real t0, fmi2Real H, fmi2Boolean no_prior) {
  Instance* c = (Instance*)comp;
  double hs, bound = 1e6;
  long n, i;
  int k;
  (void)no_prior;
  if (c == NULL) return fmi2Error;
  if (c->phase != ST_STEP) return fail(c, "%s", "fmi2DoStep outside the stepping phase");
  if (!(H > 0) || !isfinite(H) || !isfinite(t0))
    return fail(c, "%s", "fmi2DoStep: the communication step must be > 0 and finite");
  /* Sub-steps of equal length no longer than step_size; the loop's time is
   * t0 + i hs exactly, never accumulated. */
  n = (long)ceil(H / c->v.h - 1e-9);
  if (n < 1) n = 1;
  hs = H / (double)n;
  for (i = 0; i < n; ++i) {
    double ti = t0 + (double)i * hs;
    c->arg[0] = &ti;
    c->arg[1] = c->v.s;
    c->arg[2] = c->v.u;
    c->arg[3] = c->v.P;
    c->arg[4] = &hs;
    c->res[0] = c->s_next;
    if (FMU_STEP(c->arg, c->res, c->iw, c->w, 0)) {
      c->phase = ST_ERROR;
      return fail(c, "%s", "the loop step failed");
    }
    for (k = 0; k < FMU_NS; ++k) {
      if (!isfinite(c->s_next[k]) || fabs(c->s_next[k]) > bound) {
        char msg[160];
        snprintf(msg, sizeof msg, "the simulation diverged at t = %.9g s: try a smaller "
                 "step_size", ti + hs);
        c->phase = ST_ERROR;
        return fail(c, "%s", msg);
      }
    }
    memcpy(c->v.s, c->s_next, sizeof c->v.s);
  }
  c->v.t = t0 + H;
  c->y_valid = 0;
  return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
  return fail((Instance*)c, "%s", "fmi2DoStep is synchronous: there is nothing to cancel");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status* v) {
  (void)s; (void)v;
  return fail((Instance*)c, "%s", "fmi2GetStatus: fmi2DoStep is synchronous");
}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real* v) {
  Instance* inst = (Instance*)c;
  if (inst != NULL && s == fmi2LastSuccessfulTime && v != NULL) {
    *v = inst->v.t;
    return fmi2OK;
  }
  return fail(inst, "%s", "fmi2GetRealStatus: only fmi2LastSuccessfulTime");
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer* v) {
  (void)s; (void)v;
  return fail((Instance*)c, "%s", "fmi2GetIntegerStatus: not provided");
}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean* v) {
  (void)s; (void)v;
  return fail((Instance*)c, "%s", "fmi2GetBooleanStatus: not provided");
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String* v) {
  (void)s; (void)v;
  return fail((Instance*)c, "%s", "fmi2GetStringStatus: not provided");
}
