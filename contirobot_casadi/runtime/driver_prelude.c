/* The common head of the chunk drivers (loop_run.c and esdirk_run.c).
 *
 * Shipped with contirobot_casadi; the generator puts it after its defines
 * (CR_PREFIX, CR_NS, CR_NQ, CR_NZ, CR_NX, CR_NT, CR_SAMPLED) and before the
 * driver: the symbol names, the declarations of the generated functions, the
 * size of one output row.  Plain C99.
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
